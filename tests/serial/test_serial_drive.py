"""The serial drive against the simulated controller on a pty pair."""

from __future__ import annotations

import logging
import math

import pytest

from drivers.base import DriveNotFoundError, DriveState, WantedState
from drivers.config import ConfigError
from drivers.serial.drive import SerialDrive, SerialDriveSettings
from drivers.serial.protocol import AXIS_IDLE, ProtocolError
from drivers.serial.sim import SimulatedSerialDrive


def at_speed(drive: SerialDrive, rpm: float) -> bool:
    return drive.state is DriveState.ENABLED and abs(drive.actual_velocity - rpm) < 1.0


def test_command_and_feedback_round_trip(ticks_never_wait, loop, steady_drive: SerialDrive, serial_sim: SimulatedSerialDrive) -> None:
    steady_drive.enable()
    steady_drive.set_velocity(900.0)
    durations = loop.until(steady_drive, lambda: at_speed(steady_drive, 900.0), 5.0)
    assert at_speed(steady_drive, 900.0)
    assert serial_sim.command_turns_s[0] == pytest.approx(15.0)
    assert steady_drive.position_turns > 0
    ticks_never_wait(durations)
    health = steady_drive.diagnostics()
    assert health["errors"] == 0
    # The exchange (up to four lines on the pty) is timed; it is bounded by the port timeout.
    assert 0 < health["last_exchange_ms"] <= health["max_exchange_ms"]
    assert health["max_exchange_ms"] < 4 * steady_drive.settings.timeout_s * 1000
    steady_drive.disable()
    loop.until(steady_drive, lambda: steady_drive.state is DriveState.DISABLED and abs(steady_drive.actual_velocity) < 1, 5.0)
    assert steady_drive.state is DriveState.DISABLED


def test_garbage_answers_are_counted_and_survived(ticks_never_wait, loop, steady_drive: SerialDrive, serial_sim: SimulatedSerialDrive) -> None:
    steady_drive.enable()
    steady_drive.set_velocity(300.0)
    loop.until(steady_drive, lambda: at_speed(steady_drive, 300.0), 5.0)
    serial_sim.garbage = True
    durations = loop.until(steady_drive, lambda: steady_drive.diagnostics()["protocol_errors"] >= 5, 3.0)
    assert steady_drive.diagnostics()["protocol_errors"] >= 5
    assert isinstance(steady_drive.last_error, ProtocolError)
    assert steady_drive.diagnostics()["internal_errors"] == 0  # every garbage line was typed
    serial_sim.garbage = False
    steady_drive.set_velocity(600.0)
    durations += loop.until(steady_drive, lambda: at_speed(steady_drive, 600.0), 5.0)
    assert at_speed(steady_drive, 600.0)
    ticks_never_wait(durations)


def test_silent_controller_goes_offline_and_comes_back(ticks_never_wait, loop, serial_drive: SerialDrive, serial_sim: SimulatedSerialDrive) -> None:
    serial_drive.enable()
    serial_drive.set_velocity(300.0)
    loop.until(serial_drive, lambda: at_speed(serial_drive, 300.0), 5.0)
    serial_sim.silent = True
    durations = loop.until(serial_drive, lambda: serial_drive.state is DriveState.OFFLINE, 3.0)
    assert serial_drive.state is DriveState.OFFLINE and serial_drive.actual_velocity == 0.0
    assert serial_drive.wanted_state is WantedState.DISABLED and serial_drive.velocity_command == 0.0
    serial_sim.silent = False
    durations += loop.until_back_disabled(serial_drive)  # not re-enabled on its own
    # The controller, which never stopped, was told to idle at zero on the way back.
    assert serial_sim.axis_state[0] == AXIS_IDLE and serial_sim.command_turns_s[0] == 0.0
    serial_drive.enable()
    serial_drive.set_velocity(300.0)
    durations += loop.until(serial_drive, lambda: at_speed(serial_drive, 300.0), 5.0)
    assert at_speed(serial_drive, 300.0)
    ticks_never_wait(durations)


@pytest.mark.timeout(60)
def test_vanished_port_is_reopened_in_the_background(ticks_never_wait, loop, serial_pair, serial_sim: SimulatedSerialDrive, serial_drive: SerialDrive) -> None:
    serial_drive.enable()
    serial_drive.set_velocity(450.0)
    loop.until(serial_drive, lambda: at_speed(serial_drive, 450.0), 5.0)
    serial_sim.stop()
    serial_pair.stop()  # both pty ends vanish
    durations = loop.until(serial_drive, lambda: serial_drive.state is DriveState.OFFLINE, 3.0)
    durations += loop.until(serial_drive, lambda: serial_drive.diagnostics()["link_errors"] >= 2, 3.0)
    assert serial_drive.diagnostics()["link_errors"] >= 2
    assert serial_drive.state is DriveState.OFFLINE
    assert "odrive" in serial_drive.diagnostics()["last_error"]

    serial_pair.start()
    with SimulatedSerialDrive(serial_pair.device_end) as restarted:
        durations += loop.until_back_disabled(serial_drive)  # not re-enabled on its own
        assert restarted.axis_state[0] == AXIS_IDLE and restarted.command_turns_s[0] == 0.0
        serial_drive.enable()
        serial_drive.set_velocity(450.0)
        durations += loop.until(serial_drive, lambda: at_speed(serial_drive, 450.0), 5.0)
        assert at_speed(serial_drive, 450.0)
        assert serial_drive.diagnostics()["reopens"] >= 1
        ticks_never_wait(durations)


def test_axis_error_is_a_fault_cleared_by_reset(loop, steady_drive: SerialDrive, serial_sim: SimulatedSerialDrive) -> None:
    steady_drive.enable()
    steady_drive.set_velocity(300.0)
    loop.until(steady_drive, lambda: at_speed(steady_drive, 300.0), 5.0)
    serial_sim.inject_error(0x40)
    loop.until(steady_drive, lambda: steady_drive.state is DriveState.FAULT, 3.0)
    assert steady_drive.fault is not None and steady_drive.fault.code == 0x40
    steady_drive.reset_fault()
    loop.until(steady_drive, lambda: at_speed(steady_drive, 300.0), 5.0)
    assert at_speed(steady_drive, 300.0) and steady_drive.fault is None


def test_open_on_a_missing_port_names_it(tmp_path) -> None:
    missing = str(tmp_path / "no-such-tty")
    drive = SerialDrive(SerialDriveSettings.from_mapping({"name": "left", "port": missing}))
    with pytest.raises(DriveNotFoundError, match="left.*no-such-tty"):
        drive.open()
    drive.close()


def test_bad_settings_name_the_field() -> None:
    with pytest.raises(ConfigError, match="motor"):
        SerialDriveSettings.from_mapping({"port": "/dev/x", "motor": 3}, "cart.toml [drives.right]")
    with pytest.raises(ConfigError, match="port: required"):
        SerialDriveSettings.from_mapping({}, "cart.toml [drives.right]")


def test_lost_drive_forgets_its_commands_and_comes_back_disabled_until_enabled(
    ticks_never_wait, loop, serial_drive: SerialDrive, serial_sim: SimulatedSerialDrive,
    caplog: pytest.LogCaptureFixture,
) -> None:
    serial_drive.enable()
    serial_drive.set_velocity(600.0)
    loop.until(serial_drive, lambda: at_speed(serial_drive, 600.0), 5.0)
    caplog.set_level(logging.WARNING, logger="ladder.drivers.serial")
    serial_sim.silent = True  # it still hears and obeys requests, but never answers
    durations = loop.until(serial_drive, lambda: serial_drive.state is DriveState.OFFLINE, 3.0)
    assert serial_drive.state is DriveState.OFFLINE
    assert serial_drive.wanted_state is WantedState.DISABLED and serial_drive.velocity_command == 0.0
    lost = [r.getMessage() for r in caplog.records if "forgotten" in r.getMessage()]
    assert len(lost) == 1 and "'odrive' lost (link down: odrive: no answer" in lost[0]

    # While it is offline the exchanges go on, carrying idle at zero only. (An exchange already
    # on its way when the loss was seen may still carry the old command: count from idle on.)
    durations += loop.until(serial_drive, lambda: serial_sim.axis_state[0] == AXIS_IDLE, 3.0)
    since_idle = len(serial_sim.velocity_commands)
    durations += loop.until(serial_drive, lambda: len(serial_sim.velocity_commands) >= since_idle + 3, 3.0)
    assert serial_drive.state is DriveState.OFFLINE and serial_sim.axis_state[0] == AXIS_IDLE
    assert set(list(serial_sim.velocity_commands)[since_idle:]) == {(0, 0.0)}

    serial_sim.silent = False
    durations += loop.until_back_disabled(serial_drive)
    assert serial_sim.axis_state[0] == AXIS_IDLE
    ticks_never_wait(durations)

    serial_drive.enable()
    serial_drive.set_velocity(600.0)
    loop.until(serial_drive, lambda: at_speed(serial_drive, 600.0), 5.0)
    assert at_speed(serial_drive, 600.0)


def test_set_velocity_refuses_non_finite_numbers(steady_drive: SerialDrive) -> None:
    steady_drive.set_velocity(100.0)
    for bad in (math.nan, math.inf, -math.inf, "100", True):
        with pytest.raises(ValueError, match=r"drive 'odrive'.*finite number"):
            steady_drive.set_velocity(bad)
    assert steady_drive._command_rpm == 100.0  # unchanged by the refused values
