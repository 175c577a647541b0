"""Fixtures for the serial tests: a socat pty pair with the simulated controller on one end."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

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
