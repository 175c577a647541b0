"""A cyclic synchronous position drive on a real SocketCAN vcan0: the driver and the simulated
drive each on a socket of their own, a target and a SYNC every tick, then targets that stop.

The same test runs on python-can ``virtual`` everywhere; the SocketCAN one is marked ``vcan``:
``tools/vcan-vm tests/can/test_vcan_cyclic.py`` runs it in a VM whose kernel has CAN, where Python
runs ~18x slower (``LADDER_TEST_TIME_FACTOR``): the tick and every timeout are scaled, and no
timing is judged, only what the drive did per SYNC.
"""

from __future__ import annotations

import time
import uuid

import pytest

from drivers.base import DriveState
from drivers.canbus import CanBusSettings
from drivers.canopen import CanOpenNetwork, CanOpenNetworkSettings, Cia402Drive, Cia402DriveSettings
from drivers.canopen.sim import SimulatedCia402Drive, Simulation
from tests.support import time_factor

FACTOR = time_factor()
TICK_S = 0.02 * FACTOR
NODE = 12
MISSED_TARGETS_LIMIT = 3


@pytest.fixture(params=["virtual", pytest.param("socketcan", marks=pytest.mark.vcan)])
def bus(request: pytest.FixtureRequest) -> CanBusSettings:
    if request.param == "socketcan":
        return CanBusSettings(interface="socketcan", channel=request.getfixturevalue("vcan_channel"))
    return CanBusSettings(interface="virtual", channel=f"cyclic-{uuid.uuid4().hex[:8]}")


@pytest.mark.timeout(300)
def test_a_cyclic_position_drive_follows_its_targets_and_faults_when_they_stop(bus):
    simulation = Simulation(interface=bus.interface, channel=bus.channel).start()
    sim = simulation.add(SimulatedCia402Drive(NODE, counts_per_revolution=4096,
                                              missed_targets_limit=MISSED_TARGETS_LIMIT,
                                              sync_timeout_periods=25))
    network = CanOpenNetwork(CanOpenNetworkSettings(
        bus=bus,
        controller_heartbeat_ms=round(100 * FACTOR),
    ))
    drive = Cia402Drive(network, Cia402DriveSettings(
        node_id=NODE, mode_of_operation="cyclic_position", cycle_period_ms=round(TICK_S * 1000, 3),
        heartbeat_period_ms=round(100 * FACTOR), heartbeat_timeout_ms=round(400 * FACTOR),
        controller_heartbeat_timeout_ms=round(500 * FACTOR), tpdo_timeout_syncs=15,
        boot_timeout_s=2.0 * FACTOR, sdo_timeout_s=0.3 * FACTOR, close_timeout_s=0.5 * FACTOR,
    ))
    try:
        network.open()
        drive.open()

        def tick(write: bool = True) -> None:
            if write:
                drive.write()
            network.send_sync()
            time.sleep(TICK_S)  # the loop's own period
            drive.read()

        drive.read()
        drive.enable()
        for _ in range(50):
            tick()
            if drive.state is DriveState.ENABLED:
                break
        assert drive.state is DriveState.ENABLED, drive.diagnostics()
        start = drive.actual_position
        step = 100
        lags = []
        for count in range(1, 31):
            drive.set_target_position(start + step * count)
            tick()
            if count > 5:
                lags.append(start + step * count - drive.actual_position)
        assert drive.state is DriveState.ENABLED and sim.fault_code is None
        assert all(0 <= lag <= 4 * step for lag in lags), lags  # a tick of feedback, one of interpolation
        assert drive.diagnostics()["statusword"]["value"] & 0x1000  # the drive follows the command
        syncs = 0
        while drive.state is not DriveState.FAULT:  # SYNC goes on, the targets stop
            tick(write=False)
            syncs += 1
            assert syncs <= MISSED_TARGETS_LIMIT + 10, drive.diagnostics()
        print(f"{bus.interface} {bus.channel}: CSP lag {min(lags)}..{max(lags)} counts for {step} a tick; FAULT after {syncs} SYNCs "
              f"without a target: {drive.fault.text}")
        assert MISSED_TARGETS_LIMIT <= syncs <= MISSED_TARGETS_LIMIT + 2
        assert drive.fault.code == 0x8700
    finally:
        drive.close()
        network.close()
        simulation.stop()
