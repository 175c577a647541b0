"""The dashboard serves its own origin only, times out half-open connections, bounds its pages."""

from __future__ import annotations

import asyncio
import json
import time

import aiohttp
import pytest

from ladder.dashboard import TOKEN_HEADER, DashboardError, start_dashboard
from ladder.dashboard.server import BODY_TIMEOUT_S, IDLE_TIMEOUT_S, MAX_PAGES
from ladder.testing import SteppedHost
from tests.support import time_factor

EVIL = "http://evil.example"


async def _handshake(url: str, **options) -> tuple[int, dict | None]:
    """Open the live stream: (101 and the hello message) or (the refusal's status, None)."""
    async with aiohttp.ClientSession() as session:
        try:
            async with session.ws_connect(url + "ws", **options) as connection:
                message = await connection.receive(timeout=10)
                return 101, json.loads(message.data)
        except aiohttp.WSServerHandshakeError as error:
            return error.status, None


def test_a_cross_site_websocket_is_refused_403(stepped) -> None:
    _host, server = stepped
    own = server.url.rstrip("/")
    assert asyncio.run(_handshake(server.url, origin=EVIL)) == (403, None)
    assert asyncio.run(_handshake(server.url, origin=f"http://127.0.0.1.evil.example:{server.port}"))[0] == 403
    assert asyncio.run(_handshake(server.url, origin="null"))[0] == 403
    status, hello = asyncio.run(_handshake(server.url, origin=own))
    assert status == 101 and hello["type"] == "hello", "the page's own origin streams"
    assert asyncio.run(_handshake(server.url))[0] == 101, "a program without an Origin streams"


def test_a_dns_rebinding_request_is_refused_403(stepped, http) -> None:
    host, server = stepped
    for path in ("api/state", "", "metrics", "dashboard.js"):
        status, reply, _ = http(server.url + path, headers={"Host": f"evil.example:{server.port}"})
        assert status == 403, path
    assert "Host 'evil.example:" in reply["error"]
    for own in (f"127.0.0.1:{server.port}", f"localhost:{server.port}", "localhost:9000", f"[::1]:{server.port}"):
        status, state, _ = http(server.url + "api/state", headers={"Host": own})
        assert status == 200 and state["cart"] == "DashboardCart", own  # 9000: an SSH tunnel's port


def test_a_write_from_a_foreign_page_is_refused_even_with_the_token(stepped, http) -> None:
    host, server = stepped
    token = {TOKEN_HEADER: "test-token-5f1c"}
    status, reply, _ = http(f"{server.url}api/fields/v_cmd", method="POST", body={"value": 1.0},
                            headers={**token, "Origin": EVIL})
    assert status == 403 and "Origin 'http://evil.example'" in reply["error"]
    assert host.cart.v_cmd == 0.0
    status, _, _ = http(f"{server.url}api/fields/v_cmd", method="POST", body={"value": 1.0},
                        headers={**token, "Origin": server.url.rstrip("/")})
    assert status == 200 and host.cart.v_cmd == 1.0


def test_an_allowed_extra_origin_streams_and_others_still_do_not(cart_class) -> None:
    host = SteppedHost(cart_class)
    host.start()
    server = start_dashboard(host, ("127.0.0.1", 0), allowed_origins=["https://Cart.Example:443/"])
    try:
        proxied = {"Host": "cart.example"}
        status, _ = asyncio.run(_handshake(server.url, origin="https://cart.example", headers=proxied))
        assert status == 101
        assert asyncio.run(_handshake(server.url, origin="https://shop.example", headers=proxied))[0] == 403
        assert asyncio.run(_handshake(server.url, origin=EVIL))[0] == 403
    finally:
        server.stop()
        host.stop()
    for bad in ("cart.example", "https://cart.example/dashboard", "ftp://cart.example"):
        with pytest.raises(DashboardError, match="origin"):
            start_dashboard(host, ("127.0.0.1", 0), allowed_origins=[bad])


async def _closed_after(port: int, send: bytes, limit_s: float) -> tuple[float, bytes]:
    """Connect, send ``send``, then nothing: how long until the server closes, and what it said."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    started = time.monotonic()
    writer.write(send)
    await writer.drain()
    received = b""
    try:
        while True:
            chunk = await asyncio.wait_for(reader.read(65536), limit_s - (time.monotonic() - started))
            if not chunk:
                return time.monotonic() - started, received
            received += chunk
    except asyncio.TimeoutError:
        return float("inf"), received
    finally:
        writer.close()


@pytest.mark.timeout(90)
def test_half_open_connections_are_closed_within_the_idle_timeout(stepped) -> None:
    _host, server = stepped
    limit_s = IDLE_TIMEOUT_S + BODY_TIMEOUT_S + 20 * time_factor()
    partial_body = (
        b"POST /api/fields/v_cmd HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Ladder-Token: test-token-5f1c\r\n"
        b"Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"value\": "
    )

    async def all_at_once() -> list[tuple[float, bytes]]:
        return await asyncio.gather(
            _closed_after(server.port, b"", limit_s),  # connects, sends nothing
            _closed_after(server.port, b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\n", limit_s),  # slowloris
            _closed_after(server.port, b"GET /dashboard.css HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n", limit_s),  # idle
            _closed_after(server.port, partial_body, limit_s),  # a body that never arrives
        )

    silent, partial_head, idle, slow_body = asyncio.run(all_at_once())
    bound = IDLE_TIMEOUT_S + 5 * time_factor()
    assert silent[0] < bound and silent[1] == b"", f"a silent connection stayed open {silent[0]:.1f} s"
    assert partial_head[0] < bound, f"a partial request head stayed open {partial_head[0]:.1f} s"
    assert idle[1].startswith(b"HTTP/1.1 200") and idle[0] < bound, f"an idle keep-alive stayed {idle[0]:.1f} s"
    assert slow_body[0] < BODY_TIMEOUT_S + bound, f"a body that never came held {slow_body[0]:.1f} s"
    assert slow_body[1].startswith(b"HTTP/1.1 408"), slow_body[1][:200]
    assert b"did not arrive within" in slow_body[1]


def test_live_pages_are_bounded(stepped) -> None:
    _host, server = stepped

    async def one_too_many() -> tuple[int, int]:
        async with aiohttp.ClientSession() as session:
            pages = [await session.ws_connect(server.url + "ws") for _ in range(MAX_PAGES)]
            try:
                await session.ws_connect(server.url + "ws")
            except aiohttp.WSServerHandshakeError as error:
                refused = error.status
            else:
                refused = 101
            await pages.pop().close()
            deadline = time.monotonic() + 10 * time_factor()
            while server.clients >= MAX_PAGES and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            status, _ = await _handshake(server.url)
            for page in pages:
                await page.close()
            return refused, status

    refused, after_one_left = asyncio.run(one_too_many())
    assert refused == 503, f"page {MAX_PAGES + 1} was answered {refused}"
    assert after_one_left == 101, "a page may join once another has left"
