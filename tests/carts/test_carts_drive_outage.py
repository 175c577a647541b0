"""The reference single-axis carts on real drivers and simulated peers, under CartHost: a drive
lost mid-run stops the cart; its driver forgets its commands and the drive comes back DISABLED,
and the cart drives again because its own logic asks (``enabled`` is true: it calls ``enable()``).
With ``enabled`` false the drive stays DISABLED after the outage."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from carts.modbus_vfd import ModbusVfdCart
from carts.serial_drive import SerialDriveCart
from drivers.base import DriveState
from drivers.modbus.sim import DriveDynamics, SimulatedDrive, SimulatedModbusServer
from drivers.serial.ptypair import PtyPair
from drivers.serial.sim import SimulatedSerialDrive
from ladder import CartHost

SPEED_MPS = 0.5


def wait_for(condition: Callable[[], bool], timeout_s: float) -> bool:
    """Poll ``condition`` (set by the cart's loop threads) until it holds or the deadline passes."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def at_speed(host: CartHost) -> bool:
    return host.cart.stop_reason == "" and abs(host.cart.speed - SPEED_MPS) < 0.01


@pytest.fixture
def modbus_peer() -> Iterator[tuple[SimulatedDrive, list[SimulatedModbusServer]]]:
    # No comm watchdog on the device: only the driver can stop it while the link is down.
    sim_drive = SimulatedDrive(dynamics=DriveDynamics(watchdog_s=60.0))
    servers = [SimulatedModbusServer([sim_drive], tcp=("127.0.0.1", 0)).start()]
    yield sim_drive, servers
    for server in servers:
        server.stop()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("cart_enabled", [True, False], ids=["cart-enables-again", "cart-disabled"])
def test_modbus_vfd_cart_after_an_outage(modbus_peer, cart_enabled: bool) -> None:
    sim_drive, servers = modbus_peer
    port = servers[0].port
    # A stopped server is noticed by its closed connection, not by the timeout: the timeout is
    # generous for the first answers on a loaded machine.
    link = {"port": port, "timeout_s": 0.5, "reconnect_max_s": 0.2}
    host = CartHost(ModbusVfdCart, config={"traction": {"name": "vfd", "link": link}})
    host.start()
    try:
        host.cart.speed_cmd = SPEED_MPS
        assert wait_for(lambda: at_speed(host), 10.0), host.cart.diagnostics()
        servers[0].stop()
        assert wait_for(lambda: host.cart.stop_reason == "drive vfd offline", 3.0), host.cart.stop_reason
        assert sim_drive.enabled  # nothing reaches the device while the link is down
        host.cart.enabled = cart_enabled
        servers.append(SimulatedModbusServer([sim_drive], tcp=("127.0.0.1", port)).start())
        if cart_enabled:
            # Back, the drive is held at zero (the restart rule) until the operator's reset.
            waiting = "waiting for reset_faults after: drive vfd offline"
            assert wait_for(lambda: host.cart.stop_reason == waiting and host.cart.drive.state is DriveState.ENABLED,
                            10.0), (host.cart.stop_reason, host.cart.diagnostics())
            assert wait_for(lambda: abs(host.cart.speed) < 0.01, 10.0), host.cart.speed
            assert not wait_for(lambda: abs(host.cart.speed) >= 0.01, 0.5)  # and stays there
            assert sim_drive.setpoint_rpm == 0.0
            host.cart.reset_faults = True
            # The measured speed alone is not "driving again": with the drive enabled too.
            driving_again = lambda: (host.cart.drive.state is DriveState.ENABLED  # noqa: E731
                                     and sim_drive.enabled and at_speed(host))
            assert wait_for(driving_again, 10.0), host.cart.diagnostics()
        else:
            assert wait_for(lambda: host.cart.drive.state is DriveState.DISABLED, 5.0), host.cart.diagnostics()
            assert not wait_for(lambda: host.cart.drive.state is not DriveState.DISABLED, 0.5)
            assert not sim_drive.enabled and sim_drive.setpoint_rpm == 0.0
            assert host.cart.stop_reason == "disabled"
        stats = host.stats()["Control"]
        assert stats.errors == 0 and stats.restarts == 0
    finally:
        host.stop()


@pytest.mark.timeout(60)
def test_serial_drive_cart_drives_again_after_the_controller_was_silent_and_a_reset(tmp_path: Path) -> None:
    with PtyPair(tmp_path, "odrive") as pair, SimulatedSerialDrive(pair.device_end) as controller:
        host = CartHost(SerialDriveCart, config={"traction": {"name": "odrive", "port": pair.driver_end}})
        host.start()
        try:
            host.cart.speed_cmd = SPEED_MPS
            assert wait_for(lambda: at_speed(host), 10.0), host.cart.diagnostics()
            controller.silent = True
            assert wait_for(lambda: host.cart.stop_reason == "drive odrive offline", 3.0), host.cart.stop_reason
            controller.silent = False
            waiting = "waiting for reset_faults after: drive odrive offline"
            assert wait_for(lambda: host.cart.stop_reason == waiting, 10.0), host.cart.stop_reason
            assert not wait_for(lambda: host.cart.stop_reason != waiting, 0.5)  # held at zero
            host.cart.reset_faults = True
            assert wait_for(lambda: at_speed(host), 10.0), host.cart.diagnostics()
            stats = host.stats()["Control"]
            assert stats.errors == 0 and stats.restarts == 0
        finally:
            host.stop()
