"""Fixtures for the serial tests: a socat pty pair with the simulated controller on one end."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from drivers.base import DriveState, WantedState
from drivers.serial.drive import SerialDrive, SerialDriveSettings
from drivers.serial.ptypair import PtyPair
from drivers.serial.sim import SimulatedSerialDrive


class SerialLoop:
    """The test's 50 Hz loop over one drive (a stand-in for the Ladder host); sleeps to deadlines."""

    def until(self, drive: SerialDrive, condition: Callable[[], bool], seconds: float) -> list[float]:
        durations: list[float] = []
        start = time.monotonic()
        tick = 0
        while time.monotonic() - start < seconds:
            began = time.perf_counter()
            drive.read()
            drive.write()
            durations.append(time.perf_counter() - began)
            if condition():
                break
            tick += 1
            delay = start + tick * 0.02 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        return durations

    def until_back_disabled(self, drive: SerialDrive, seconds: float = 10.0) -> list[float]:
        """Tick a lost drive until it is back; check it is DISABLED at zero and stays so for 0.5 s."""
        durations = self.until(drive, lambda: drive.state is not DriveState.OFFLINE, seconds)
        assert drive.state is DriveState.DISABLED, drive.diagnostics()
        assert drive.wanted_state is WantedState.DISABLED and drive.velocity_command == 0.0
        durations += self.until(drive, lambda: drive.state is not DriveState.DISABLED, 0.5)
        assert drive.state is DriveState.DISABLED and abs(drive.actual_velocity) < 1.0, drive.diagnostics()
        return durations


@pytest.fixture
def loop() -> SerialLoop:
    return SerialLoop()


@pytest.fixture
def serial_pair(tmp_path: Path) -> Iterator[PtyPair]:
    with PtyPair(tmp_path, "odrive") as pair:
        yield pair


@pytest.fixture
def serial_sim(serial_pair: PtyPair) -> Iterator[SimulatedSerialDrive]:
    with SimulatedSerialDrive(serial_pair.device_end) as simulator:
        yield simulator


@pytest.fixture
def serial_drive(serial_pair: PtyPair, serial_sim: SimulatedSerialDrive) -> Iterator[SerialDrive]:
    drive = SerialDrive(
        SerialDriveSettings.from_mapping({"name": "odrive", "port": serial_pair.driver_end, "reconnect_max_s": 0.3})
    )
    drive.open()
    yield drive
    drive.close()


def check_ticks_never_wait(durations: list[float]) -> None:
    """Assert ticks only handed commands over and picked results up, never waiting on the link.

    The median is what a tick costs (a tick doing bus I/O would cost at least one transaction,
    ~0.2 ms on TCP, ~3 ms on RTU); the max allows a GIL hand-over on a busy 2-core machine
    (5 ms switch interval) but not a transaction timeout (100 ms). bench/ has the tight figures.
    """
    assert durations, "no ticks ran"
    ordered = sorted(durations)
    median = ordered[len(ordered) // 2]
    assert median < 0.001, f"median tick {median * 1000:.2f} ms"
    assert ordered[-1] < 0.015, f"longest tick {ordered[-1] * 1000:.2f} ms"


@pytest.fixture
def ticks_never_wait() -> Callable[[list[float]], None]:
    return check_ticks_never_wait
