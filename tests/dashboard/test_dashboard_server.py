"""The dashboard server: where it listens, its live stream, its page files, stopping."""

from __future__ import annotations

import asyncio
import json
import re
import socket
import time
from pathlib import Path

import aiohttp
import pytest

import ladder.dashboard
from ladder.dashboard import DashboardError, start_dashboard
from ladder.testing import SteppedHost

PACKAGE = Path(ladder.dashboard.__file__).parent


def port_refuses(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.settimeout(2)
        return probe.connect_ex((host, port)) != 0


def test_port_zero_binds_a_free_port_on_exactly_the_given_address(cart_class, http) -> None:
    host = SteppedHost(cart_class)
    server = start_dashboard(host, ("127.0.0.1", 0))
    try:
        assert server.port and server.port > 0
        assert server.url == f"http://127.0.0.1:{server.port}/"
        assert http(server.url)[0] == 200
        assert port_refuses("127.0.0.2", server.port), "bound to 127.0.0.1 only, not every address"
    finally:
        server.stop()
    assert port_refuses("127.0.0.1", server.port), "stop() closes the socket"


def test_a_busy_port_is_a_clear_error(cart_class) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        started = time.monotonic()
        with pytest.raises(DashboardError, match=rf"cannot listen on 127\.0\.0\.1:{port}: .*address already in use") as raised:
            start_dashboard(SteppedHost(cart_class), ("127.0.0.1", port))
        assert time.monotonic() - started < 5
        assert isinstance(raised.value, OSError), "the ladder command runs on without a dashboard on OSError"


@pytest.mark.parametrize("port", [-1, 70000, "8765", True])
def test_a_bad_port_is_a_clear_error(cart_class, port) -> None:
    with pytest.raises(DashboardError, match="is not a port number"):
        start_dashboard(SteppedHost(cart_class), ("127.0.0.1", port))


@pytest.mark.parametrize("bind_host", ["", None])
def test_an_empty_bind_address_is_refused_rather_than_every_interface(cart_class, bind_host) -> None:
    with pytest.raises(DashboardError, match="is not a host"):
        start_dashboard(SteppedHost(cart_class), (bind_host, 0))


STATE_ELEMENT = re.compile(r'<script id="initial-state" type="application/json">(.*?)</script>', re.S)


def test_page_files_are_served_and_need_nothing_from_outside(cart_class, http) -> None:
    server = start_dashboard(SteppedHost(cart_class), ("127.0.0.1", 0))
    try:
        for path, kind in [("", "text/html"), ("dashboard.js", "text/javascript"), ("dashboard.css", "text/css")]:
            status, text, content_type = http(server.url + path)
            assert status == 200 and content_type.startswith(kind)
            if not path:  # the page, with the host's state filled in
                text = STATE_ELEMENT.sub('<script id="initial-state" type="application/json"></script>', text)
            assert text == (PACKAGE / (path or "index.html")).read_text()
            assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}/", text), f"{path}: no CDN or outside URL"
    finally:
        server.stop()


HOSTILE = '</script><script>document.title="owned"</script><!-- & \u2028 >'


def test_the_page_arrives_with_the_hosts_state_in_it_whatever_its_strings_hold(cart_class, http) -> None:
    host = SteppedHost(cart_class)
    host.start()
    host.advance(1000)
    host.cart.v_cmd = 0.75
    readings = host.cart.diagnostics()
    host.cart.diagnostics = lambda: {**readings, HOSTILE: {"state": HOSTILE, "note": HOSTILE}}
    host.cart.toast(HOSTILE)
    server = start_dashboard(host, ("127.0.0.1", 0))
    try:
        status, page, content_type = http(server.url)
    finally:
        server.stop()
        host.stop()
    assert status == 200 and content_type.startswith("text/html")
    embedded = STATE_ELEMENT.findall(page)
    assert len(embedded) == 1, "one state element, not ended early by a </script> in the data"
    assert "<" not in embedded[0] and ">" not in embedded[0] and "&" not in embedded[0]
    state = json.loads(embedded[0])
    assert state["type"] == "hello" and state["cart"] == "DashboardCart"
    assert [loop["name"] for loop in state["loops"]] == ["Control", "Telemetry"]
    assert state["sample"]["loops"][0]["ticks"] == host.stats()["Control"].ticks == 51
    assert state["sample"]["fields"]["v_cmd"] == 0.75
    assert state["sample"]["devices"][HOSTILE] == {"state": HOSTILE, "note": HOSTILE, "summary": ["state", "note"]}
    assert state["toasts"][-1]["text"] == HOSTILE
    assert state["history"]["fields"] == ["v_cmd", "v_est", "battery_v"]


async def _next(connection: aiohttp.ClientWebSocketResponse, kind: str, deadline: float) -> dict:
    while True:
        remaining = deadline - time.monotonic()
        assert remaining > 0, f"no {kind!r} message in time"
        message = await connection.receive(timeout=remaining)
        assert message.type == aiohttp.WSMsgType.TEXT, message
        data = json.loads(message.data)
        if data["type"] == kind:
            return data


def test_stream_sends_the_cart_then_live_samples_and_toasts(running) -> None:
    host, server = running

    async def watch() -> tuple[dict, list[dict], dict, dict]:
        deadline = time.monotonic() + 20
        async with aiohttp.ClientSession() as session:
            async with session.ws_connect(server.url + "ws") as connection:
                hello = await _next(connection, "hello", deadline)
                samples = [await _next(connection, "sample", deadline) for _ in range(3)]
                host.cart.inject_fault = True
                toast = await _next(connection, "toast", deadline)
                while True:
                    after = await _next(connection, "sample", deadline)
                    if after["loops"][0]["restarts"] >= 1 and after["loops"][0]["state"] == "running":
                        return hello, samples, toast, after

    hello, samples, toast, after = asyncio.run(watch())
    assert hello["cart"] == "DashboardCart"
    assert [loop["name"] for loop in hello["loops"]] == ["Control", "Telemetry"]
    assert hello["loops"][0]["interval_ms"] == 20
    fields = {field["name"]: field for field in hello["fields"]}
    assert fields["v_cmd"] == {
        "name": "v_cmd", "kind": "upper_io", "type": "float", "unit": "m/s", "minimum": -1.5,
        "maximum": 1.5, "description": "commanded speed", "writable": True, "plotted": True,
        "stale_after_ms": None,
    }
    assert not fields["v_est"]["writable"] and not fields["control_ticks"]["writable"]
    ticks = [sample["loops"][0]["ticks"] for sample in samples]
    assert ticks == sorted(ticks) and ticks[-1] > ticks[0], "tick counts go up from sample to sample"
    assert samples[-1]["devices"]["wheel_drive"]["state"] == "operation_enabled"
    assert set(samples[-1]["fields"]) == set(fields)
    assert toast["text"] == "Ladder broken: injected fault"
    assert toast["loop"] == "Control" and toast["level"] == "error" and toast["count"] == 1
    assert after["loops"][0]["errors"] == 1
    assert after["loops"][0]["last_error"] == "injected fault"
    assert host.cart.diagnostics_threads == {"ladder-dashboard"}, "sampling runs off the loop threads"


def test_samples_are_taken_once_for_all_pages_and_only_while_watched(running) -> None:
    host, server = running

    async def watch() -> tuple[int, int]:
        deadline = time.monotonic() + 20
        async with aiohttp.ClientSession() as session:
            pages = [await session.ws_connect(server.url + "ws") for _ in range(3)]
            for page in pages:
                await _next(page, "hello", deadline)
            before = server.samples_sent
            received = [0, 0, 0]
            while min(received) < 5:
                for index, page in enumerate(pages):
                    await _next(page, "sample", deadline)
                    received[index] += 1
            taken = server.samples_sent - before
            for page in pages:
                await page.close()
            return taken, sum(received)

    taken, received = asyncio.run(watch())
    assert server.clients == 0 or _wait_for(lambda: server.clients == 0)
    assert taken < received, "three pages share one sampler"
    idle = server.samples_sent
    assert not _wait_for(lambda: server.samples_sent > idle + 1, 0.5), "no sampling without pages"


def _wait_for(condition, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


def test_stop_is_bounded_and_idempotent_with_a_page_connected(running) -> None:
    host, server = running

    async def connect_then_stop() -> tuple[float, aiohttp.WSMsgType]:
        deadline = time.monotonic() + 10
        async with aiohttp.ClientSession() as session:
            async with session.ws_connect(server.url + "ws") as connection:
                await _next(connection, "hello", deadline)
                started = time.monotonic()
                await asyncio.get_running_loop().run_in_executor(None, server.stop)
                elapsed = time.monotonic() - started
                message = await connection.receive(timeout=5)
                while message.type == aiohttp.WSMsgType.TEXT:
                    message = await connection.receive(timeout=5)
                return elapsed, message.type

    elapsed, closing = asyncio.run(connect_then_stop())
    assert elapsed < 3
    assert closing in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING)
    server.stop()
    server.stop()
    assert host.running, "stopping the dashboard leaves the cart running"
    assert port_refuses("127.0.0.1", server.port)


def test_state_endpoint_reads_without_a_token(stepped, http) -> None:
    host, server = stepped
    status, state, _ = http(server.url + "api/state")
    assert status == 200
    assert state["cart"] == "DashboardCart"
    assert state["sample"]["fields"]["v_cmd"] == host.cart.v_cmd
    assert state["sample"]["loops"][0]["ticks"] == host.stats()["Control"].ticks


def test_an_unknown_field_is_null_in_the_api_and_absent_from_the_metrics(stepped, http) -> None:
    """A lower IO field whose device is lost reads None: null in JSON (never NaN, which is no
    JSON), no sample in /metrics (Prometheus: absent, not zero)."""
    host, server = stepped
    host.cart.battery_v = None
    status, state, _ = http(server.url + "api/state")
    assert status == 200
    assert state["sample"]["fields"]["battery_v"] is None
    status, text, _ = http(server.url + "metrics")
    assert status == 200
    assert 'field="v_est"' in text and 'field="battery_v"' not in text
