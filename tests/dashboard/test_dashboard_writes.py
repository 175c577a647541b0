"""Writing fields through the dashboard: the token check, validation, and what may be written."""

from __future__ import annotations

import logging
import time

import pytest

from ladder.dashboard import TOKEN_HEADER, DashboardError, start_dashboard
from ladder.dashboard.server import MAX_BODY_BYTES
from ladder.testing import SteppedHost

from_token = {TOKEN_HEADER: "test-token-5f1c"}


def write(http, server, field: str, value, headers=None, raw: bytes | None = None):
    body = None if raw is not None else {"value": value}
    return http(f"{server.url}api/fields/{field}", method="POST", body=body, raw=raw,
                headers=headers if headers is not None else dict(from_token))


def test_no_token_is_refused_and_changes_nothing(stepped, http) -> None:
    host, server = stepped
    status, reply, _ = write(http, server, "v_cmd", 1.0, headers={})
    assert status == 401
    assert "token" in reply["error"] and "read-only" in reply["error"]
    assert host.cart.v_cmd == 0.0


@pytest.mark.parametrize("wrong", ["test-token-5f1", "test-token-5f1cX", "TEST-TOKEN-5F1C", "ünïcode"])
def test_wrong_token_is_refused_and_changes_nothing(stepped, http, wrong: str) -> None:
    host, server = stepped
    for headers in ({TOKEN_HEADER: wrong}, {"Authorization": f"Bearer {wrong}"}):
        encoded = {name: text.encode().decode("latin-1") for name, text in headers.items()}
        status, reply, _ = write(http, server, "v_cmd", 1.0, headers=encoded)
        assert status == 403
        assert "wrong token" in reply["error"]
    assert host.cart.v_cmd == 0.0


def test_right_token_writes_the_field(stepped, http) -> None:
    host, server = stepped
    before = time.time()
    status, reply, _ = write(http, server, "v_cmd", 1.25)
    assert status == 200
    written = reply.pop("time")
    assert reply == {"field": "v_cmd", "value": 1.25, "previous": 0.0}
    assert before <= written <= time.time(), "the host time of the write: samples from then on show it"
    assert host.cart.v_cmd == 1.25
    host.advance(200)
    assert host.cart.v_est > 0.5, "the loop uses the written command"


def test_bearer_authorization_is_accepted(stepped, http) -> None:
    host, server = stepped
    status, _, _ = write(http, server, "v_cmd", "-0.5", headers={"Authorization": "Bearer test-token-5f1c"})
    assert status == 200
    assert host.cart.v_cmd == -0.5


def test_values_are_converted_to_the_field_type(stepped, http) -> None:
    host, server = stepped
    assert write(http, server, "enabled", "false")[0] == 200
    assert host.cart.enabled is False
    assert write(http, server, "gear", "3")[0] == 200
    assert host.cart.gear == 3 and isinstance(host.cart.gear, int)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("v_cmd", "fast", "field 'v_cmd': expected float, got 'fast'"),
        ("v_cmd", 9.0, "field 'v_cmd': 9.0 is above maximum 1.5"),
        ("v_cmd", -2, "field 'v_cmd': -2.0 is below minimum -1.5"),
        ("v_cmd", "nan", "field 'v_cmd': expected a finite float, got 'nan'"),
        ("v_cmd", None, "field 'v_cmd': expected float, got None"),
        ("v_cmd", True, "field 'v_cmd': expected float, got True"),
        ("gear", "1.5", "field 'gear': expected int, got '1.5'"),
        ("gear", 7, "field 'gear': 7 is above maximum 3"),
        ("enabled", "maybe", "field 'enabled': expected bool, got 'maybe'"),
        # strict: a bool field takes true or false only, an int field whole numbers only
        ("enabled", 2, "field 'enabled': expected bool, got 2"),
        ("enabled", "off", "field 'enabled': expected bool, got 'off'"),
        ("gear", 1.9, "field 'gear': expected int, got 1.9"),
    ],
)
def test_bad_value_is_refused_with_a_message_and_changes_nothing(stepped, http, field, value, message) -> None:
    host, server = stepped
    before = getattr(host.cart, field)
    status, reply, _ = write(http, server, field, value)
    assert status == 400
    assert reply["error"] == message
    assert getattr(host.cart, field) == before


BODY = "field 'v_cmd': the request body"


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (b"1.5", f'{BODY} must be a JSON object like {{"value": 1.5}}, got a number'),
        (b"[1.5]", f'{BODY} must be a JSON object like {{"value": 1.5}}, got an array'),
        (b"{not json", f'{BODY} must be JSON like {{"value": 1.5}} (Expecting property name enclosed in '
                       "double quotes: line 1 column 2 (char 1))"),
        (b'{"velocity": 1.5}', f'{BODY} has no "value": send {{"value": 1.5}}'),
        (b'{"value": 1.0, "force": true}', f"{BODY} has unexpected keys 'force'; send {{\"value\": 1.5}}"),
        (b"\xff\xfe", f"{BODY} is not UTF-8 text (byte 0)"),
        (b'{"value": [1.0]}', "field 'v_cmd': expected a single value, got an array"),
        (b'{"value": {"x": 1}}', "field 'v_cmd': expected a single value, got an object"),
    ],
)
def test_malformed_body_is_refused_with_a_message(stepped, http, raw: bytes, message: str) -> None:
    host, server = stepped
    status, reply, _ = write(http, server, "v_cmd", None, raw=raw)
    assert (status, reply["error"]) == (400, message)
    assert host.cart.v_cmd == 0.0


@pytest.mark.parametrize(
    ("field", "raw", "message"),
    [
        ("gear", b'{"value": Infinity}',
         "field 'gear': the request body has Infinity, which is not a JSON number; send a finite number"),
        ("v_cmd", b'{"value": -Infinity}',
         "field 'v_cmd': the request body has -Infinity, which is not a JSON number; send a finite number"),
        ("v_cmd", b'{"value": NaN}',
         "field 'v_cmd': the request body has NaN, which is not a JSON number; send a finite number"),
        ("gear", b'{"value": 1e999}',
         "field 'gear': the request body has 1e999, a number too large for a float"),
    ],
)
def test_non_finite_numbers_are_refused_naming_the_field(stepped, http, field, raw, message) -> None:
    host, server = stepped
    before = getattr(host.cart, field)
    status, reply, _ = write(http, server, field, None, raw=raw)
    assert (status, reply["error"]) == (400, message)
    assert getattr(host.cart, field) == before


def test_deeply_nested_body_is_a_400_not_a_recursion_error(stepped, http, caplog) -> None:
    host, server = stepped
    status, reply, _ = write(http, server, "v_cmd", None, raw=b"[" * 100_000)
    assert (status, reply["error"]) == (413, f"field 'v_cmd': the request body is over {MAX_BODY_BYTES} bytes")
    for raw in (b"[" * 30_000, b'{"value": ' + b"[" * 20_000 + b"]" * 20_000 + b"}"):  # under the limit
        status, reply, _ = write(http, server, "v_cmd", None, raw=raw)
        assert (status, reply["error"]) == (
            400, """field 'v_cmd': the request body is nested too deeply; send {"value": 1.5}"""
        )
    assert host.cart.v_cmd == 0.0
    assert not [record for record in caplog.records if record.levelno >= logging.ERROR]


@pytest.mark.parametrize(
    ("content_type", "message"),
    [
        ("application/json; charset=klingon",
         "field 'v_cmd': the request body declares charset 'klingon', which is unknown; send UTF-8 JSON"),
        ("application/json; charset=utf-16",
         "field 'v_cmd': the request body declares charset 'utf-16'; JSON is sent as UTF-8"),
    ],
)
def test_charset_other_than_utf8_is_refused(stepped, http, content_type: str, message: str) -> None:
    host, server = stepped
    status, reply, _ = write(http, server, "v_cmd", None, raw=b'{"value": 1.0}',
                             headers={**from_token, "Content-Type": content_type})
    assert (status, reply["error"]) == (400, message)
    assert host.cart.v_cmd == 0.0
    status, _, _ = write(http, server, "v_cmd", None, raw=b'{"value": 1.0}',
                         headers={**from_token, "Content-Type": "application/json; charset=UTF-8"})
    assert status == 200 and host.cart.v_cmd == 1.0


def test_oversized_body_is_refused_413(stepped, http) -> None:
    host, server = stepped
    raw = b'{"value": 1.0, "padding": "' + b"x" * 200_000 + b'"}'
    status, reply, _ = write(http, server, "v_cmd", None, raw=raw)
    assert status == 413
    assert reply["error"] == f"field 'v_cmd': the request body is over {MAX_BODY_BYTES} bytes"
    assert host.cart.v_cmd == 0.0


@pytest.mark.parametrize(
    ("field", "value", "expected"),
    [("gear", [2], "field 'gear': expected a single value, got an array"),
     ("enabled", {"on": True}, "field 'enabled': expected a single value, got an object")],
)
def test_wrong_json_types_name_the_field(stepped, http, field, value, expected) -> None:
    host, server = stepped
    before = getattr(host.cart, field)
    status, reply, _ = write(http, server, field, value)
    assert (status, reply["error"]) == (400, expected)
    assert getattr(host.cart, field) == before


def test_any_coerce_failure_is_a_400_naming_the_field(stepped, http, monkeypatch) -> None:
    """Whatever the field's check raises (an int of 1e308, a TypeError) is the caller's problem."""
    host, server = stepped
    field = type(host.cart).__dict__["gear"]

    def overflowing(value, **_options):
        return int(float("inf"))

    monkeypatch.setattr(field, "coerce", overflowing)
    status, reply, _ = write(http, server, "gear", 2)
    assert status == 400
    assert reply["error"].startswith("field 'gear': ") and "infinity" in reply["error"]
    assert host.cart.gear == 1


def test_an_unexpected_error_is_a_logged_500(stepped, http, monkeypatch, caplog) -> None:
    host, server = stepped

    def broken(*_arguments):
        raise KeyError("bug")

    monkeypatch.setattr(server, "_hello", broken)
    with caplog.at_level(logging.ERROR, logger="ladder.dashboard"):
        status, reply, _ = http(server.url + "api/state")
    assert status == 500
    assert "the cart's log has the details" in reply["error"]
    logged = [record for record in caplog.records if "GET /api/state" in record.getMessage()]
    assert logged and logged[0].exc_info is not None, "the traceback is logged, under ladder.dashboard"


@pytest.mark.parametrize(("field", "kind"), [("v_est", "lower_io"), ("control_ticks", "monitor")])
def test_only_upper_io_fields_can_be_written(stepped, http, field: str, kind: str) -> None:
    host, server = stepped
    before = getattr(host.cart, field)
    status, reply, _ = write(http, server, field, 1.0)
    assert status == 403
    assert reply["error"] == f"field {field!r} is {kind}: only upper_io fields can be written"
    assert getattr(host.cart, field) == before


def test_unknown_field_and_plain_attributes_are_refused(stepped, http) -> None:
    host, server = stepped
    for name in ("warp", "speed", "config", "__class__"):
        status, reply, _ = write(http, server, name, 1.0)
        assert status == 404
        assert reply["error"] == f"cart DashboardCart has no field {name!r}"
    assert host.cart.speed != 1.0


def test_token_is_checked_before_anything_else(stepped, http) -> None:
    _host, server = stepped
    status, reply, _ = write(http, server, "no_such_field", "x", headers={})
    assert status == 401, "without the token a page learns nothing about the fields"


def test_write_before_the_cart_exists_is_refused(cart_class, http) -> None:
    host = SteppedHost(cart_class)
    server = start_dashboard(host, ("127.0.0.1", 0), token="early")
    try:
        status, reply, _ = write(http, server, "v_cmd", 1.0, headers={TOKEN_HEADER: "early"})
    finally:
        server.stop()
    assert status == 409
    assert "not started" in reply["error"]


def test_a_fresh_random_token_is_made_unless_given(cart_class) -> None:
    host = SteppedHost(cart_class)
    first = start_dashboard(host, ("127.0.0.1", 0))
    second = start_dashboard(host, ("127.0.0.1", 0))
    try:
        assert first.token != second.token
        assert len(first.token) >= 20
    finally:
        first.stop()
        second.stop()
    with pytest.raises(DashboardError, match="empty token"):
        start_dashboard(host, ("127.0.0.1", 0), token="")


def test_a_page_checks_its_token_before_it_offers_writes(stepped, http) -> None:
    host, server = stepped
    url = server.url + "api/token"
    assert http(url, method="POST", headers=dict(from_token))[:2] == (200, {"write": True})
    status, reply, _ = http(url, method="POST", headers={TOKEN_HEADER: "test-token-5f1"})
    assert status == 403 and "wrong token" in reply["error"]
    status, reply, _ = http(url, method="POST", headers={})
    assert status == 401 and "read-only" in reply["error"]
    status, reply, _ = http(url, method="POST", headers={**from_token, "Origin": "http://evil.example"})
    assert status == 403 and "Origin 'http://evil.example'" in reply["error"], "a foreign page cannot probe it"
    assert http(url, headers=dict(from_token))[0] == 405, "a check is a POST, as writes are"
    assert host.cart.v_cmd == 0.0
