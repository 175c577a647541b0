"""No command edge is lost on the serial drive: each wanted state handed over while the background
exchange is busy reaches the controller, in order; a fault reset is kept until it was sent."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from drivers.base import DriveState
from drivers.serial.drive import SerialDrive, SerialDriveSettings
from drivers.serial.protocol import AXIS_CLOSED_LOOP, AXIS_IDLE
from drivers.serial.ptypair import PtyPair
from drivers.serial.sim import SimulatedSerialDrive


@pytest.fixture
def patient_drive(serial_pair: PtyPair, serial_sim: SimulatedSerialDrive) -> Iterator[SerialDrive]:
    """A drive whose answers may take long enough for a test to hold the controller (and which
    a late answer on a loaded machine does not make stale: these tests are not about losses)."""
    drive = SerialDrive(SerialDriveSettings.from_mapping({
        "name": "odrive", "port": serial_pair.driver_end, "timeout_s": 3.0, "stale_after_s": 3.0,
    }))
    drive.open()
    yield drive
    drive.close()


def tick(drive: SerialDrive) -> None:
    drive.read()
    drive.write()


def is_subsequence(wanted: list, seen: list) -> bool:
    remaining = iter(seen)
    return all(item in remaining for item in wanted)


def hand_over_while_busy(
    drive: SerialDrive, simulator: SimulatedSerialDrive, commands: list[Callable[[], None]]
) -> None:
    simulator.hold()
    try:
        tick(drive)  # wakes the exchange, whose first line is held
        assert simulator.request_held.wait(2.0), "the exchange never reached the held controller"
        exchanges = drive.diagnostics()["exchanges"]
        for command in commands:
            command()
            tick(drive)
        assert drive.diagnostics()["exchanges"] == exchanges  # all handed to a busy exchange
    finally:
        simulator.release()


def at_speed(drive: SerialDrive, rpm: float) -> bool:
    return drive.state is DriveState.ENABLED and abs(drive.actual_velocity - rpm) < 1.0


@pytest.mark.parametrize("edge", ["quick-stop", "enable", "fault-reset"])
def test_edge_handed_over_while_exchange_is_busy_reaches_the_controller(
    loop, patient_drive: SerialDrive, serial_sim: SimulatedSerialDrive, edge: str
) -> None:
    drive = patient_drive
    if edge != "enable":
        drive.enable()
        drive.set_velocity(600.0)
        loop.until(drive, lambda: at_speed(drive, 600.0), 5.0)
        assert at_speed(drive, 600.0)
    if edge == "fault-reset":
        serial_sim.inject_error(0x40)
        loop.until(drive, lambda: drive.state is DriveState.FAULT, 3.0)
        assert drive.state is DriveState.FAULT
    velocity_mark = len(serial_sim.velocity_commands)
    state_mark = len(serial_sim.state_requests)
    clears_before = serial_sim.error_clears

    if edge == "quick-stop":
        commands, sent = [drive.quick_stop, drive.enable], (lambda: list(serial_sim.velocity_commands)[velocity_mark:])
        expected = [(0, 0.0), (0, 10.0)]  # a zero command for a tick, then 600 rpm again
    elif edge == "enable":
        commands, sent = [drive.enable, drive.disable], (lambda: list(serial_sim.state_requests)[state_mark:])
        expected = [(0, AXIS_CLOSED_LOOP), (0, AXIS_IDLE)]
    else:
        commands, sent = [drive.reset_fault, lambda: None], (lambda: [serial_sim.error_clears - clears_before])
        expected = [1]
    hand_over_while_busy(drive, serial_sim, commands)
    loop.until(drive, lambda: is_subsequence(expected, sent()), 3.0)

    assert is_subsequence(expected, sent()), f"controller saw {sent()}"
    if edge == "fault-reset":
        loop.until(drive, lambda: at_speed(drive, 600.0), 5.0)
        assert at_speed(drive, 600.0) and drive.fault is None
    loop.until(drive, lambda: drive.diagnostics()["commands_pending"] == 0, 1.0)
    assert drive.diagnostics()["commands_pending"] == 0


def test_quick_stop_brakes_in_closed_loop_and_reads_as_quick_stop(
    loop, serial_drive: SerialDrive, serial_sim: SimulatedSerialDrive
) -> None:
    serial_drive.enable()
    serial_drive.set_velocity(600.0)
    loop.until(serial_drive, lambda: at_speed(serial_drive, 600.0), 5.0)
    serial_drive.quick_stop()
    loop.until(serial_drive, lambda: abs(serial_drive.actual_velocity) < 1.0, 5.0)
    assert serial_drive.state is DriveState.QUICK_STOP
    assert abs(serial_drive.actual_velocity) < 1.0
    assert serial_sim.axis_state[0] == AXIS_CLOSED_LOOP and serial_sim.command_turns_s[0] == 0.0
