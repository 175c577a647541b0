"""Fixtures for the serial tests: a socat pty pair with the simulated controller on one end."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from drivers.serial.drive import SerialDrive, SerialDriveSettings
from drivers.serial.ptypair import PtyPair
from drivers.serial.sim import SimulatedSerialDrive
from drivers.testing import DriveTickLoop, check_ticks_never_wait


@pytest.fixture
def loop() -> DriveTickLoop:
    return DriveTickLoop()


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
    """A drive for tests about losing the controller: it notices silence within half a second.

    The answer timeout (0.15 s) is three times the default, because the simulated controller
    shares this process and on a loaded machine an answer may come tens of milliseconds late.
    """
    drive = SerialDrive(SerialDriveSettings.from_mapping({
        "name": "odrive", "port": serial_pair.driver_end, "timeout_s": 0.15, "stale_after_s": 0.5,
        "reconnect_max_s": 0.3,
    }))
    drive.open()
    yield drive
    drive.close()


@pytest.fixture
def steady_drive(serial_pair: PtyPair, serial_sim: SimulatedSerialDrive) -> Iterator[SerialDrive]:
    """A drive for tests that are not about timeouts: the simulated controller shares this
    process, so on a loaded machine an answer may come late; a late answer must not look like a
    lost link."""
    drive = SerialDrive(SerialDriveSettings.from_mapping({
        "name": "odrive", "port": serial_pair.driver_end, "timeout_s": 0.5, "stale_after_s": 1.0,
        "reconnect_max_s": 0.3,
    }))
    drive.open()
    yield drive
    drive.close()


@pytest.fixture
def ticks_never_wait() -> Callable[[list[float]], None]:
    return check_ticks_never_wait
