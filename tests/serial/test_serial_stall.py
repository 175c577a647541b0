"""The simulated controller's stall (a blocked motor) over a real pty: what is answered on the
wire and what the serial driver reads while the axis is stalled and after; the bench's ``stall``
fault on a serial axis; and the reference scenario serial_drive_stall failing on a cart whose
follow watch is taken out."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from bench.control import SerialControl
from bench.faults import DEVICE_FAULTS, DEVICE_KEYS, Device
from carts.serial_drive import SerialDriveCart
from drivers.base import DriveState
from drivers.serial.drive import SerialDrive
from drivers.serial.ptypair import PtyPair
from drivers.serial.sim import SimulatedSerialDrive
from ladder import use_ladder_logic
from ladder.scenario import run_scenario

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[2]
STALL_SCENARIO = REPO / "carts" / "scenarios" / "serial_drive_stall.scenario.toml"
# ODrive firmware 0.5's AxisState enum: AXIS_STATE_CLOSED_LOOP_CONTROL = 8.
CLOSED_LOOP_CONTROL = 8


@pytest.fixture
def raw_port(tmp_path: Path) -> Iterator[tuple[serial.Serial, SimulatedSerialDrive]]:
    """The driver end of a pty pair opened with pyserial (no driver of ours), the simulated
    controller on the other end."""
    with PtyPair(tmp_path, "odrive") as pair, SimulatedSerialDrive(pair.device_end) as simulator:
        port = serial.Serial(pair.driver_end, 115200, timeout=2.0)
        try:
            yield port, simulator
        finally:
            port.close()


def ask(port: serial.Serial, line: str) -> str:
    """Send one request line and return the one reply line, without its CRLF."""
    port.write(line.encode("ascii") + b"\n")
    reply = port.readline()
    assert reply.endswith(b"\r\n"), f"{line!r} answered {reply!r}"
    return reply[:-2].decode("ascii")


def feedback(port: serial.Serial, motor: int) -> tuple[float, float]:
    """``f <motor>``: (position in turns, velocity in turns/s) as the firmware prints them."""
    position, velocity = ask(port, f"f {motor}").split(" ")
    return float(position), float(velocity)


def wait_for_velocity(port: serial.Serial, motor: int, turns_s: float, seconds: float = 5.0) -> float:
    """Ask ``f`` until the velocity is within 0.01 turns/s of ``turns_s``; the last velocity read."""
    deadline = time.monotonic() + seconds
    velocity = feedback(port, motor)[1]
    while abs(velocity - turns_s) > 0.01 and time.monotonic() < deadline:
        velocity = feedback(port, motor)[1]
    return velocity


def test_a_stalled_axis_answers_zero_velocity_a_still_position_and_no_error_on_the_wire(raw_port) -> None:
    port, simulator = raw_port
    for motor, turns_s in ((0, 10.0), (1, 5.0)):
        port.write(f"w axis{motor}.requested_state {CLOSED_LOOP_CONTROL}\nv {motor} {turns_s}\n".encode())
    assert wait_for_velocity(port, 0, 10.0) == pytest.approx(10.0, abs=0.01)
    assert wait_for_velocity(port, 1, 5.0) == pytest.approx(5.0, abs=0.01)

    simulator.stall(0)
    position, velocity = feedback(port, 0)
    assert velocity == 0.0
    assert ask(port, "r axis0.encoder.vel_estimate") == "0.000000"
    # The controller does not notice: still in closed loop, no error, the command taken as given.
    assert ask(port, "r axis0.current_state") == str(CLOSED_LOOP_CONTROL)
    assert ask(port, "r axis0.error") == "0"
    assert ask(port, "r axis0.controller.input_vel") == "10.000000"
    port.write(b"v 0 12\n")  # a new command is taken, and not followed either
    assert ask(port, "r axis0.controller.input_vel") == "12.000000"
    deadline = time.monotonic() + 0.5
    while time.monotonic() < deadline:  # half a second of asking: the axis never moves
        assert feedback(port, 0) == (position, 0.0)
    assert feedback(port, 1)[1] == pytest.approx(5.0, abs=0.01)  # the other axis runs on

    simulator.end_stall(0)
    assert wait_for_velocity(port, 0, 12.0) == pytest.approx(12.0, abs=0.01)
    assert feedback(port, 0)[0] > position


def test_the_driver_reads_the_stalled_axis_enabled_at_zero_speed_and_at_speed_again_after(
    loop, steady_drive: SerialDrive, serial_sim: SimulatedSerialDrive,
) -> None:
    loop.reach_speed(steady_drive, 600.0)
    assert steady_drive.actual_velocity == pytest.approx(600.0, abs=1.0)

    serial_sim.stall(0)
    loop.until(steady_drive, lambda: steady_drive.actual_velocity == 0.0, 2.0)
    assert steady_drive.actual_velocity == 0.0
    position = steady_drive.position_turns
    readings: list[tuple[DriveState, float, float]] = []

    def read_on() -> bool:  # half a second of ticks, each reading kept
        readings.append((steady_drive.state, steady_drive.actual_velocity, steady_drive.position_turns))
        return False

    loop.until(steady_drive, read_on, 0.5)
    assert len(readings) >= 5
    assert set(readings) == {(DriveState.ENABLED, 0.0, position)}
    assert steady_drive.fault is None
    assert serial_sim.command_turns_s[0] == pytest.approx(10.0)  # 600 rpm, still commanded

    serial_sim.end_stall(0)
    loop.until(steady_drive, lambda: abs(steady_drive.actual_velocity - 600.0) < 1.0, 5.0)
    assert steady_drive.state is DriveState.ENABLED
    assert steady_drive.actual_velocity == pytest.approx(600.0, abs=1.0)


def test_the_bench_stall_fault_stalls_the_named_axis_and_is_observed(serial_pair, serial_sim) -> None:
    assert {"stall", "stall_end"} <= set(DEVICE_FAULTS["serial axis"])
    assert DEVICE_FAULTS["serial axis"]["stall"].ends == "stall_end"
    assert "stall" in DEVICE_KEYS["serial axis"]
    devices = [Device("odrive", "controller", "serial controller"),
               Device("odrive", "axis0", "serial axis", ("0",), {"motor": 0}),
               Device("odrive", "axis1", "serial axis", ("1",), {"motor": 1})]
    control = SerialControl(devices, serial_sim, serial_pair)
    control.inject("axis1", "stall", {})
    observed = control.observe()
    assert observed["odrive:axis1"]["stall"] is True and observed["odrive:axis0"]["stall"] is False
    assert serial_sim.stalled == [False, True]
    control.inject("axis1", "stall_end", {})
    assert control.observe()["odrive:axis1"]["stall"] is False
    with pytest.raises(ValueError, match="odrive:controller.*no fault 'stall'"):
        control.inject("controller", "stall", {})


class SerialDriveCartWithoutFollowWatch(SerialDriveCart):
    """SerialDriveCart whose Control loop never trips on a wheel that does not follow."""

    @use_ladder_logic(interval_ms=20)
    class Control(SerialDriveCart.Control):
        def daemon_val(self, *arguments, **keywords) -> bool:
            return True


@pytest.mark.timeout(120)
def test_the_stall_scenario_fails_on_a_cart_without_its_follow_watch() -> None:
    # On SerialDriveCart itself it passes: it is collected from carts/scenarios as a test item.
    mutant = run_scenario(STALL_SCENARIO, cart=SerialDriveCartWithoutFollowWatch)
    assert not mutant.passed
    failed = {failure.expectation.describe() for failure in mutant.failures}
    assert "a toast matching 'wheel does not follow its command: cart stopped' within 1.5 s" in failed
    assert "stop_reason matches 'wheel not following its command' within 1.5 s" in failed
    assert mutant.failed_steps == [3]
