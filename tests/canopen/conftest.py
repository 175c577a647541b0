"""Fixtures for the CANopen driver tests: a simulated bus, the controller's network, a tick loop."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import can
import canopen
import pytest

from drivers.canbus import CanBusSettings
from drivers.canopen.drive import Cia402Drive
from drivers.canopen.network import CanOpenNetwork
from drivers.canopen.settings import CanOpenNetworkSettings, Cia402DriveSettings
from drivers.canopen.sim import Simulation

THIRD_PARTY_EDS = str(Path(__file__).parent / "data" / "acme_vd200.eds")
IO_MODULE_EDS = str(Path(__file__).parent / "data" / "io_module_401.eds")  # CiA 401, not a drive
TICK_S = 0.02
HEARTBEAT_TIMEOUT_MS = 300  # three of the default 100 ms heartbeat periods
TPDO_TIMEOUT_SYNCS = 15  # 300 ms at 50 Hz, for the same reason
# A simulated drive in a cyclic mode faults when no SYNC came for this many periods; the default 3
# (60 ms at 50 Hz) is what real drives allow, but the test's loop shares a loaded machine with the
# drive. Tests that judge the SYNC watch give sync_timeout_periods themselves.
SYNC_TIMEOUT_PERIODS = 25


@pytest.fixture
def channel() -> str:
    """A virtual CAN channel no other test uses."""
    return f"canopen-test-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def simulation(channel: str) -> Iterator[Simulation]:
    simulation = Simulation(interface="virtual", channel=channel).start()
    yield simulation
    simulation.stop()


@pytest.fixture
def network(channel: str) -> Iterator[CanOpenNetwork]:
    network = CanOpenNetwork(
        CanOpenNetworkSettings(bus=CanBusSettings(interface="virtual", channel=channel))
    )
    network.open()
    yield network
    network.close()


@pytest.fixture
def master(channel: str) -> Iterator[canopen.Network]:
    """python canopen's own master on the test channel: the independent peer of the drive tests."""
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    yield network
    network.sync.stop()
    network.disconnect()


@pytest.fixture
def other_master(channel: str) -> Iterator[canopen.Network]:
    """Someone else on the bus: python canopen's own master on a network of its own."""
    other = canopen.Network()
    other.connect(interface="virtual", channel=channel)
    yield other
    other.disconnect()


@pytest.fixture
def raw_bus(channel: str) -> Iterator[can.BusABC]:
    """A plain python-can bus on the test channel: sends any frame, and receives every frame."""
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


def received_frames(bus: can.BusABC) -> list[can.Message]:
    """Every frame ``bus`` has received and not yet handed out, in bus order."""
    frames = []
    while (message := bus.recv(0)) is not None:
        frames.append(message)
    return frames


@pytest.fixture
def open_drive(network: CanOpenNetwork) -> Iterator[Callable[..., Cia402Drive]]:
    """Open a drive on the test network with settings given as keywords; closed afterwards."""
    drives: list[Cia402Drive] = []

    def make(**settings: object) -> Cia402Drive:
        if "heartbeat_period_ms" not in settings:
            # The simulated drives share this process (and its GIL) with the test: on a loaded
            # machine a heartbeat can come 50 ms late, which the default 1.5 periods would call
            # a lost drive. Tests that judge loss detection give the period (and so the default).
            settings.setdefault("heartbeat_timeout_ms", HEARTBEAT_TIMEOUT_MS)
        # Likewise a TPDO: tests that judge the TPDO watch give tpdo_timeout_syncs.
        settings.setdefault("tpdo_timeout_syncs", TPDO_TIMEOUT_SYNCS)
        drive = Cia402Drive(network, Cia402DriveSettings(**settings))
        drive.open()
        drives.append(drive)
        return drive

    yield make
    for drive in drives:
        drive.close()


class TickLoop:
    """A plain 50 Hz deadline loop, as a cart's control loop would call the drivers."""

    def __init__(
        self, network: CanOpenNetwork, drives: Sequence[Cia402Drive], tick_s: float = TICK_S
    ) -> None:
        self.network = network
        self.drives = list(drives)
        self.tick_s = tick_s
        self.ticks = 0
        self._next = time.monotonic()

    def tick(self, decide: Callable[[], None] | None = None) -> None:
        for drive in self.drives:
            drive.read()
        if decide is not None:
            decide()
        for drive in self.drives:
            drive.write()
        self.network.send_sync()
        self.ticks += 1
        self._next += self.tick_s
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)  # the loop's own period, not synchronisation
        else:
            self._next = time.monotonic()

    def run_until(self, condition: Callable[[], bool], max_ticks: int,
                  decide: Callable[[], None] | None = None) -> int:
        """Tick until ``condition()`` holds after a read; the number of ticks it took."""
        for count in range(1, max_ticks + 1):
            self.tick(decide)
            for drive in self.drives:
                drive.read()
            if condition():
                return count
        raise AssertionError(f"condition not met within {max_ticks} ticks")
