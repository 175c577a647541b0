"""The Modbus position servo's driver against its simulated peer, on a real pymodbus server on loopback.

Each rule is written out here in its own terms and checked against what the driver reports and
what the simulated drive received:

- a point-to-point move of d counts at profile velocity v and acceleration a (equal deceleration),
  from standstill to standstill, takes d / v + v / a when d >= v² / a, else 2 √(d / a);
- degrees at the API: counts = degrees / 360 × counts_per_revolution × gear_ratio × direction;
- a disabled servo holds where it stands (its brake): it does not run back to 0 as a VFD's
  speed does, and an enable without a new target holds there;
- the loss rule of every drive here: while lost the values it feeds are unknown (None), and once
  back it stays DISABLED until enable() is called again, the device seeing only control word 0;
- a following error and a limit switch as the drive's status word reports them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any

import pytest

from drivers.base import DriveState, WrongModeError
from drivers.config import ConfigError, settings_from_mapping
from drivers.modbus.position import ModbusPositionDrive, ModbusPositionDriveSettings, trapezoid_time_s
from drivers.modbus.position_sim import FOLLOWING_ERROR_FAULT, ServoDynamics, SimulatedServo
from drivers.modbus.registers import ServoRegisterMap
from drivers.modbus.sim import SimulatedModbusServer

COUNTS_PER_REVOLUTION = 10000
GEAR = 50
VELOCITY = 20000.0  # counts/s
ACCELERATION = 40000.0  # counts/s²
REGISTERS: dict[str, Any] = {
    "profile_velocity": {"address": 3, "width": 32, "writable": True},
    "profile_acceleration": {"address": 5, "width": 32, "writable": True},
    "status_homing_required_bit": 6, "status_homed_bit": 7,
    "status_positive_limit_bit": 8, "status_negative_limit_bit": 9,
    "fault_texts": {"0x8611": "following error", "0x7500": "communication timeout"},
}


def degrees_to_counts(degrees: float) -> int:
    return round(degrees / 360.0 * COUNTS_PER_REVOLUTION * GEAR)


@pytest.fixture
def servo() -> SimulatedServo:
    return SimulatedServo(settings_from_mapping(ServoRegisterMap, REGISTERS, "test"), ServoDynamics())


@pytest.fixture
def servo_server(servo: SimulatedServo) -> Iterator[SimulatedModbusServer]:
    with SimulatedModbusServer([servo], tcp=("127.0.0.1", 0)) as server:
        yield server


def make_drive(port: int, **extra: Any) -> ModbusPositionDrive:
    return ModbusPositionDrive(ModbusPositionDriveSettings.from_mapping({
        "name": "steering", "link": {"port": port, "timeout_s": 0.5, "reconnect_max_s": 0.3},
        "registers": REGISTERS, "units": {"counts_per_revolution": COUNTS_PER_REVOLUTION, "gear_ratio": GEAR},
        "profile_velocity": VELOCITY, "profile_acceleration": ACCELERATION, **extra,
    }))


@pytest.fixture
def drive(servo_server: SimulatedModbusServer) -> Iterator[ModbusPositionDrive]:
    drive = make_drive(servo_server.port)
    drive.open()
    yield drive
    drive.close()


def enabled(loop, drive: ModbusPositionDrive) -> None:
    drive.enable()
    loop.until(drive, lambda: drive.state is DriveState.ENABLED, 3.0)
    assert drive.state is DriveState.ENABLED, drive.diagnostics()


def test_the_trapezoid_rule_written_out() -> None:
    # d >= v²/a = 10000: trapezoid. 30000 counts: 30000/20000 + 20000/40000 = 2.0 s.
    assert trapezoid_time_s(30000, VELOCITY, ACCELERATION) == pytest.approx(2.0)
    # d < v²/a: triangle, 2 √(d/a): 4000 counts: 2 √0.1 = 0.632 s.
    assert trapezoid_time_s(4000, VELOCITY, ACCELERATION) == pytest.approx(2 * math.sqrt(0.1))


@pytest.mark.timeout(30)
def test_a_step_is_reached_within_its_profile_time_and_not_before(loop, drive: ModbusPositionDrive,
                                                                   servo: SimulatedServo) -> None:
    enabled(loop, drive)
    assert drive.in_position and drive.actual_position == 0  # enabled without a target: holds here
    # 30 degrees of the output through 50:1 at 10000 counts a motor turn: 41667 counts.
    assert degrees_to_counts(30.0) == 41667
    drive.set_target_position_deg(30.0)
    assert drive.target_position == 41667
    assert drive.in_position is False  # a new target: not there until the drive says so after it
    expected_s = 41667 / VELOCITY + VELOCITY / ACCELERATION  # 2.583 s: a trapezoid
    started = time.monotonic()
    loop.until(drive, lambda: bool(drive.in_position), expected_s + 1.0)
    took = time.monotonic() - started
    assert drive.in_position, drive.diagnostics()
    assert expected_s - 0.1 <= took <= expected_s + 0.25, took  # a tick or two of the 50 Hz loop
    assert drive.actual_position == 41667 and drive.actual_position_deg == pytest.approx(30.0, abs=0.01)
    assert servo.target == 41667 and servo.profile_velocity == VELOCITY and servo.profile_acceleration == ACCELERATION
    assert drive.homed is True and drive.homing_required is False
    assert drive.positive_limit is False and drive.following_error is False


@pytest.mark.timeout(30)
def test_a_disabled_servo_holds_where_it_stands_and_enable_does_not_jump(loop, drive: ModbusPositionDrive,
                                                                         servo: SimulatedServo) -> None:
    enabled(loop, drive)
    drive.set_target_position(8000)
    loop.until(drive, lambda: bool(drive.in_position), 3.0)
    drive.disable()
    loop.until(drive, lambda: drive.state is DriveState.DISABLED, 2.0)
    loop.until(drive, lambda: False, 0.5)
    assert drive.actual_position == 8000 and servo.position == 8000  # no drift back to 0
    assert servo.targets[-1] == 8000  # while disabled the target written is the actual position
    drive.set_target_position(-2000)
    drive.disable()
    loop.until(drive, lambda: False, 0.3)
    assert servo.position == 8000  # a target given while disabled does not move it
    with pytest.raises(WrongModeError, match="position servo"):
        drive.set_velocity(100.0)


@pytest.mark.timeout(60)
def test_lost_reads_unknown_and_back_stays_disabled_until_enable(loop, servo: SimulatedServo) -> None:
    server = SimulatedModbusServer([servo], tcp=("127.0.0.1", 0)).start()
    port = server.port
    drive = make_drive(port)
    drive.open()
    try:
        enabled(loop, drive)
        drive.set_target_position(5000)
        loop.until(drive, lambda: bool(drive.in_position), 3.0)
        server.stop()
        loop.until(drive, lambda: drive.state is DriveState.OFFLINE, 3.0)
        assert drive.state is DriveState.OFFLINE
        # Unknown, not zero and not the last value seen:
        assert (drive.actual_position, drive.actual_position_deg, drive.in_position, drive.following_error,
                drive.positive_limit, drive.homed) == (None, None, None, None, None, None)
        assert drive.target_position is None  # its commands forgotten
        server = SimulatedModbusServer([servo], tcp=("127.0.0.1", port)).start()
        writes_before = len(servo.control_words)
        loop.until(drive, lambda: drive.state is not DriveState.OFFLINE, 10.0)
        loop.until(drive, lambda: False, 0.5)
        assert drive.state in (DriveState.DISABLED, DriveState.FAULT), drive.diagnostics()
        assert all(word & 0x01 == 0 for word in list(servo.control_words)[writes_before:])  # never enabled
        assert drive.actual_position == 5000
        drive.reset_fault()  # the servo tripped its 1 s watchdog while nobody wrote
        enabled(loop, drive)
        assert servo.target == 5000  # enabled without a new target: holds where it stands
    finally:
        drive.close()
        server.stop()


@pytest.mark.timeout(30)
def test_a_following_error_trips_the_drive_with_its_code_and_text(loop, drive: ModbusPositionDrive,
                                                                  servo: SimulatedServo) -> None:
    enabled(loop, drive)
    drive.set_target_position(40000)
    loop.until(drive, lambda: (drive.actual_position or 0) > 5000, 3.0)
    servo.block_load()
    # The profile runs on at up to 20000 counts/s: the 2000-count window is passed within 0.2 s.
    loop.until(drive, lambda: drive.state is DriveState.FAULT, 1.0)
    assert drive.state is DriveState.FAULT and drive.following_error is True
    assert drive.fault is not None and (drive.fault.code, drive.fault.text) == (FOLLOWING_ERROR_FAULT, "following error")
    stopped_at = drive.actual_position
    loop.until(drive, lambda: False, 0.3)
    assert drive.actual_position == stopped_at and not drive.in_position
    drive.reset_fault()
    loop.until(drive, lambda: drive.state is DriveState.ENABLED, 2.0)
    assert drive.state is DriveState.ENABLED and drive.following_error is False


@pytest.mark.timeout(30)
def test_a_limit_switch_stops_the_move_and_lets_it_back_off(loop, drive: ModbusPositionDrive,
                                                            servo: SimulatedServo) -> None:
    enabled(loop, drive)
    drive.set_target_position(40000)
    loop.until(drive, lambda: (drive.actual_position or 0) > 10000, 3.0)
    servo.close_limit("positive")
    loop.until(drive, lambda: bool(drive.positive_limit), 1.0)
    assert drive.positive_limit is True and drive.negative_limit is False
    at = drive.actual_position
    loop.until(drive, lambda: False, 0.4)
    assert drive.actual_position == at and not drive.in_position  # stopped at the switch
    drive.set_target_position(0)  # away from it: allowed
    loop.until(drive, lambda: bool(drive.in_position), 3.0)
    assert drive.in_position and drive.actual_position == 0 and drive.positive_limit is False


def test_bad_servo_configs_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"steering: profile_velocity: given, but registers.profile_velocity is absent"):
        ModbusPositionDriveSettings.from_mapping({"profile_velocity": 1000.0}, "steering")
    with pytest.raises(ConfigError, match=r"steering.registers: target: must be a writable holding register"):
        ModbusPositionDriveSettings.from_mapping({"registers": {"target": {"address": 1, "width": 32}}}, "steering")
    with pytest.raises(ConfigError, match=r"steering.units: gear_ratio: must be positive"):
        ModbusPositionDriveSettings.from_mapping({"units": {"gear_ratio": -2.0}}, "steering")
    with pytest.raises(ConfigError, match=r"status_positive_limit_bit: bit 4 is status_in_position_bit's too"):
        ModbusPositionDriveSettings.from_mapping({"registers": {"status_positive_limit_bit": 4}}, "steering")


@pytest.mark.timeout(30)
def test_the_maps_sto_fault_code_is_named_as_safe_torque_off(loop, servo_server, servo: SimulatedServo) -> None:
    sto_code = 0x5091  # the maker's code for STO, given in the map as sto_fault_code
    drive = make_drive(servo_server.port, registers={**REGISTERS, "sto_fault_code": sto_code})
    drive.open()
    try:
        enabled(loop, drive)
        servo.inject_fault(sto_code)
        loop.until(drive, lambda: drive.state is DriveState.FAULT, 2.0)
        assert drive.fault is not None and drive.fault.code == sto_code
        assert drive.fault.text.startswith("steering: STO active: drive cannot enable"), drive.fault.text
        assert drive.fault.detail == {"sto": True}
    finally:
        drive.close()
