"""The simulated drive in its own process, on udp_multicast in a private network namespace."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from drivers.base import DriveState
from drivers.canbus import open_can_bus
from drivers.canopen.drive import Cia402Drive
from drivers.canopen.network import CanOpenNetwork
from drivers.canopen.settings import CanOpenNetworkSettings, Cia402DriveSettings
from tests.support import (
    MULTICAST_GROUP,
    MULTICAST_PORT,
    PYTHON,
    NamespaceUnavailable,
    multicast_bus_settings,
    time_factor,
)

from .conftest import TickLoop

REPO = Path(__file__).resolve().parents[2]
NODE = 7
SIM_COMMAND = [
    PYTHON, "-m", "drivers.canopen.sim",
    "--interface", "udp_multicast", "--channel", MULTICAST_GROUP,
    "--bus-option", f"port={MULTICAST_PORT}", "--drive", str(NODE),
]


@pytest.mark.multicast
@pytest.mark.timeout(90)
def test_drive_in_another_process_is_enabled_driven_lost_and_recovered(network_namespace):
    settings = multicast_bus_settings()
    try:
        bus = network_namespace.call_inside(open_can_bus, settings)
    except NamespaceUnavailable as error:
        pytest.skip(str(error))
    network = CanOpenNetwork(CanOpenNetworkSettings(bus=settings), bus=bus)
    network.open()
    peer = network_namespace.start_ready_process(SIM_COMMAND, cwd=REPO, name="simulated drive")
    drive = Cia402Drive(
        network,
        Cia402DriveSettings(
            node_id=NODE, heartbeat_period_ms=100, boot_timeout_s=5.0 * time_factor(),
            tpdo_timeout_syncs=15,  # a loaded machine can hold the other process back that long
        ),
    )
    try:
        drive.open()
        loop = TickLoop(network, [drive])
        drive.enable()
        ticks = loop.run_until(lambda: drive.state is DriveState.ENABLED, 50)
        assert ticks <= 10 * time_factor()
        drive.set_velocity(900.0)
        loop.run_until(lambda: abs(drive.actual_velocity - 900.0) <= 5.0, 150)

        killed_at = time.monotonic()
        peer.popen.kill()  # the drive's power goes
        peer.popen.wait(5)
        loop.run_until(lambda: drive.state is DriveState.OFFLINE, 50)
        if time_factor() == 1:
            assert time.monotonic() - killed_at <= 0.2 + 0.02  # two periods + one tick
        assert drive.velocity_command == 0.0

        peer = network_namespace.start_ready_process(SIM_COMMAND, cwd=REPO, name="simulated drive")
        loop.run_until(lambda: drive.state is DriveState.DISABLED, int(500 * time_factor()))
        drive.enable()
        drive.set_velocity(-400.0)
        loop.run_until(lambda: abs(drive.actual_velocity + 400.0) <= 5.0, 150)
        assert drive.diagnostics()["recovered"] == 1
    finally:
        drive.close()
        network.close()
        peer.stop()
