"""Under CartHost (real loop threads, real clock): the Modbus server is killed mid-run and comes back.

The 50 Hz loop must keep ticking at its rate without a restart or an exception, the driver must
count and show the errors (cart monitors and ``diagnostics()``), and once the server returns the
drive must be back DISABLED at zero, stay so, and drive to speed again only when the cart asks
(``enable()``). Run over TCP on loopback and over RTU on a socat pty pair.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import pytest

from drivers.base import DriveState, WantedState
from drivers.modbus.drive import ModbusDrive, ModbusDriveSettings
from ladder import CartDefinition, CartHost, LadderLogic, lower_io, monitor, upper_io, use_ladder_logic

pytestmark = pytest.mark.timing  # tick counts, lateness and tick durations across an outage

INTERVAL_MS = 20
TIMEOUT_S = 0.1  # each Modbus transaction's timeout


class ReconnectTestCart(CartDefinition):
    """One Modbus drive driven at ``v_cmd``; its link health shown as monitors."""

    v_cmd = upper_io(0.0)
    enable_requests = upper_io(0, description="each increase asks the drive to enable once")
    v_est = lower_io(0.0)
    drive_online = monitor(False)
    drive_errors = monitor(0)
    drive_reconnects = monitor(0)

    def init(self) -> None:
        self.ticked = threading.Condition()
        self.drive = ModbusDrive(ModbusDriveSettings.from_mapping(self.config["drive"], "test cart drive"))
        self.drive.open()
        self.drive.enable()

    def shutdown(self) -> None:
        if getattr(self, "drive", None) is not None:
            self.drive.close()

    def diagnostics(self) -> dict[str, dict[str, Any]]:
        return {self.drive.name: self.drive.diagnostics()}

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Wait, tick by tick, until ``predicate()`` holds after a tick."""
        with self.ticked:
            return self.ticked.wait_for(predicate, timeout_s)

    def at_speed(self) -> bool:
        return self.drive.state is DriveState.ENABLED and abs(self.v_est - self.v_cmd) < 1.0

    @use_ladder_logic(interval_ms=INTERVAL_MS)
    class DriveLoop(LadderLogic["ReconnectTestCart"]):
        def __init__(self) -> None:
            self.enable_requests_seen = 0

        def operation(self, iteration: int) -> None:
            cart = self.cart
            cart.drive.read()
            if cart.enable_requests > self.enable_requests_seen:
                self.enable_requests_seen = cart.enable_requests
                cart.drive.enable()
            cart.v_est = cart.drive.actual_velocity
            health = cart.drive.diagnostics()
            cart.drive_online = health["online"]
            cart.drive_errors = health["errors"]
            cart.drive_reconnects = health["reconnects"]
            cart.drive.set_velocity(cart.v_cmd)
            cart.drive.write()
            with cart.ticked:
                cart.ticked.notify_all()


def check_loop_health(before, after, elapsed_s: float) -> None:
    """The loop ran at its rate between two snapshots, with no exception, restart or long stall."""
    ticks = after.ticks - before.ticks
    expected = elapsed_s * 1000.0 / INTERVAL_MS
    assert 0.9 * expected <= ticks <= 1.05 * expected + 1, f"{ticks} ticks in {elapsed_s:.2f} s"
    assert after.errors == 0 and after.restarts == 0 and after.last_error is None
    assert after.state.value == "running"
    # Margins for a noisy shared 2-core machine (benchmarks/ has the tight figures). What the
    # driver decides is how long a tick takes: the duration max says no tick ever waited on the
    # dead link (that would cost a whole transaction timeout), and a tick's duration may include
    # two 5 ms GIL hand-overs. When a tick starts is the scheduler's: under load a late wake-up
    # (seen: p95 75 ms beside other work) makes lateness and overruns, so only the typical
    # lateness is judged here, and the rate above says no tick was lost.
    assert after.lateness.p50_ms < 2.0, after.lateness
    assert after.duration.p95_ms < 10.0, after.duration
    assert after.duration.max_ms < TIMEOUT_S * 1000 / 2, after.duration


@pytest.mark.timeout(120)
@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_server_killed_under_cart_host_loop_keeps_ticking_errors_shown_reconnects(
    transport: str, sim_process_factory, tcp_port: int, request: pytest.FixtureRequest
) -> None:
    if transport == "tcp":
        where = ("--tcp", f"127.0.0.1:{tcp_port}")
        link = {"port": tcp_port}
    else:
        pty_pair = request.getfixturevalue("pty_pair")
        where = ("--rtu", pty_pair.device_end)
        link = {"transport": "rtu", "serial_port": pty_pair.driver_end}
    link.update(timeout_s=TIMEOUT_S, reconnect_max_s=0.5)
    server = sim_process_factory("drive", *where).start()
    host = CartHost(ReconnectTestCart, config={"drive": {"name": "left", "link": link}})
    toasts: list[Any] = []
    host.toasts.subscribe(toasts.append)
    host.start()
    try:
        cart = host.cart
        cart.v_cmd = 1000.0
        assert cart.wait_until(cart.at_speed, 10.0), cart.diagnostics()
        errors_at_kill = cart.drive_errors
        before, started = host.stats()["DriveLoop"], time.monotonic()

        server.kill()
        assert cart.wait_until(lambda: not cart.drive_online, 3.0), "drive never went offline"
        # Down for a while: reconnect attempts back off 0.05, 0.1, 0.2, 0.4 s, each one counted.
        assert cart.wait_until(lambda: cart.drive_errors >= errors_at_kill + 5, 5.0)
        assert cart.v_est == 0.0
        down = cart.diagnostics()["left"]
        assert down["state"] == "offline" and down["link_errors"] >= 3
        assert "left" in down["last_error"]
        check_loop_health(before, host.stats()["DriveLoop"], time.monotonic() - started)

        sim_process_factory("drive", *where).start()
        # Back, but not driving: the driver forgot its commands when the drive was lost.
        assert cart.wait_until(lambda: cart.drive_online, 10.0), cart.diagnostics()
        assert cart.drive_reconnects >= 1 and cart.drive.wanted_state is WantedState.DISABLED
        assert cart.drive.velocity_command == 0.0
        # It stays DISABLED at zero for as long as nobody asks (here half a second of ticks).
        assert cart.wait_until(lambda: cart.drive.state is DriveState.DISABLED, 2.0), cart.diagnostics()
        assert not cart.wait_until(lambda: cart.drive.state is not DriveState.DISABLED, 0.5)
        assert abs(cart.v_est) < 1.0 and cart.diagnostics()["left"]["state"] == "disabled"

        cart.enable_requests += 1  # the cart's own logic asks again
        assert cart.wait_until(cart.at_speed, 10.0), cart.diagnostics()
        assert cart.diagnostics()["left"]["state"] == "enabled"
        check_loop_health(before, host.stats()["DriveLoop"], time.monotonic() - started)
    finally:
        host.stop()
    after = host.stats()["DriveLoop"]
    assert after.restarts == 0 and after.errors == 0
    assert toasts == []  # no "Ladder broken": the loop never saw an exception
