"""Writing fields through the dashboard: the token check, validation, and what may be written."""

from __future__ import annotations

import pytest

from ladder.dashboard import TOKEN_HEADER, DashboardError, start_dashboard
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
    status, reply, _ = write(http, server, "v_cmd", 1.25)
    assert status == 200
    assert reply == {"field": "v_cmd", "value": 1.25, "previous": 0.0}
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
    assert write(http, server, "enabled", "off")[0] == 200
    assert host.cart.enabled is False
    assert write(http, server, "gear", "3")[0] == 200
    assert host.cart.gear == 3 and isinstance(host.cart.gear, int)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("v_cmd", "fast", "field 'v_cmd': expected float, got 'fast'"),
        ("v_cmd", 9.0, "field 'v_cmd': 9.0 is above maximum 1.5"),
        ("v_cmd", -2, "field 'v_cmd': -2.0 is below minimum -1.5"),
        ("v_cmd", "nan", "field 'v_cmd': expected float, got 'nan'"),
        ("v_cmd", None, "field 'v_cmd': expected float, got None"),
        ("v_cmd", True, "field 'v_cmd': expected float, got True"),
        ("gear", "1.5", "field 'gear': expected int, got '1.5'"),
        ("gear", 7, "field 'gear': 7 is above maximum 3"),
        ("enabled", "maybe", "field 'enabled': expected bool, got 'maybe'"),
    ],
)
def test_bad_value_is_refused_with_a_message_and_changes_nothing(stepped, http, field, value, message) -> None:
    host, server = stepped
    before = getattr(host.cart, field)
    status, reply, _ = write(http, server, field, value)
    assert status == 400
    assert reply["error"] == message
    assert getattr(host.cart, field) == before


@pytest.mark.parametrize("raw", [b"1.5", b"{not json", b'{"velocity": 1.5}', b"[1.5]", b"\xff\xfe"])
def test_malformed_body_is_refused_with_a_message(stepped, http, raw: bytes) -> None:
    host, server = stepped
    status, reply, _ = write(http, server, "v_cmd", None, raw=raw)
    assert status == 400
    assert reply["error"] == """field 'v_cmd': the request body must be JSON like {"value": 1.5}"""
    assert host.cart.v_cmd == 0.0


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
