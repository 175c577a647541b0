"""The model devices of drivers.models, checked against the real CiA 402 driver.

A stepped test is only as good as its model: each rule of position mode a cart relies on is run
on the model and on the real driver talking to its simulated drive (virtual CAN bus, 50 Hz in
real time), and both must show the same outcome; so is the ``units`` table, with the figures the
geometry gives (computed here). Then the model's own controls.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Callable, Iterator

import pytest

from drivers.base import DriveState, OperatingMode, WantedState, WrongModeError
from drivers.canbus import CanBusSettings
from drivers.canopen.drive import Cia402Drive
from drivers.canopen.network import CanOpenNetwork
from drivers.canopen.settings import CanOpenNetworkSettings, Cia402DriveSettings
from drivers.canopen.sim import SimulatedCia402Drive, Simulation
from drivers.models import ModelBattery, ModelDrive
from drivers.testing import run_at_50hz
from drivers.units import DriveUnits, UnitsError

NODE = 4
TARGET = 30  # 0.6 s for the simulated drive at 50 units/s; 0.1 s for the model at 300 units/s
# A hoist: 4096 counts a motor turn, 30:1, a drum winding 0.3 m a turn: 0.01 m a motor turn.
HOIST = DriveUnits(counts_per_revolution=4096, gear_ratio=30.0, lead_m_per_revolution=0.3)
HOIST_TOP_SPEED_MPS = 0.5  # the simulated drive's 3000 rpm (0x6081), and the model's set to match


class Rig:
    """A position-mode drive with a way to tick it, lose it and get it back."""

    drive: ModelDrive | Cia402Drive

    def ticks(self, seconds: float, decide: Callable[[], None] = lambda: None) -> list[bool]:
        """Tick for ``seconds``: read, ``decide()``, write; ``target_reached`` after each read."""
        raise NotImplementedError

    def lose(self) -> None:
        raise NotImplementedError

    def restore(self) -> None:
        raise NotImplementedError

    def received_target(self) -> int:
        """The target position (counts) as the drive itself took it."""
        raise NotImplementedError


class ModelRig(Rig):
    def __init__(self, units: DriveUnits | None = None) -> None:
        speed = 300.0 if units is None else HOIST_TOP_SPEED_MPS / 0.01 * 4096  # counts a second
        self.drive = ModelDrive("model", mode="position", position_speed_counts_s=speed, units=units)

    def ticks(self, seconds: float, decide: Callable[[], None] = lambda: None) -> list[bool]:
        reached = []
        for _ in range(round(seconds / self.drive.tick_s)):
            self.drive.read()
            reached.append(self.drive.target_reached)
            decide()
            self.drive.write()
        return reached

    def lose(self) -> None:
        self.drive.online = False

    def restore(self) -> None:
        self.drive.online = True

    def received_target(self) -> int:
        return self.drive.position_setpoint


class CanOpenRig(Rig):
    def __init__(self, units: DriveUnits | None = None) -> None:
        channel = f"models-{uuid.uuid4().hex[:8]}"
        self.simulation = Simulation(interface="virtual", channel=channel).start()
        self.network = CanOpenNetwork(CanOpenNetworkSettings(bus=CanBusSettings(interface="virtual", channel=channel)))
        self.network.open()
        counts = 1.0 if units is None else units.counts_per_revolution
        self.simulated = self.simulation.add(SimulatedCia402Drive(NODE, counts_per_revolution=counts))
        self.drive = Cia402Drive(self.network, Cia402DriveSettings(
            node_id=NODE, mode_of_operation="position", heartbeat_timeout_ms=400, recovery_retry_s=0.2,
            # As the bench configs have it: 3 SYNCs (60 ms) without a TPDO was once a loss of a
            # simulator starved beside a busy core, before the test's own loss.
            tpdo_timeout_syncs=15, units=units or DriveUnits()))
        self.drive.open()

    def ticks(self, seconds: float, decide: Callable[[], None] = lambda: None) -> list[bool]:
        reached = []

        def tick(_tick: int) -> None:
            self.drive.read()
            reached.append(self.drive.target_reached)
            decide()
            self.drive.write()
            self.network.send_sync()

        run_at_50hz(seconds, tick)
        return reached

    def lose(self) -> None:
        self.simulated.go_silent()
        self.ticks(1.5)
        assert self.drive.state is DriveState.OFFLINE

    def restore(self) -> None:
        self.simulated.resume(reboot=True)

    def received_target(self) -> int:
        return self.simulated.target_position_input

    def close(self) -> None:
        self.drive.close()
        self.network.close()
        self.simulation.stop()


def make_rig(kind: str, units: DriveUnits | None = None) -> Iterator[Rig]:
    if kind == "model":
        yield ModelRig(units)
        return
    rig = CanOpenRig(units)
    yield rig
    rig.close()


@pytest.fixture(params=["model", "canopen"])
def rig(request) -> Iterator[Rig]:
    yield from make_rig(request.param)


@pytest.fixture(params=["model", "canopen"])
def hoist_rig(request) -> Iterator[Rig]:
    yield from make_rig(request.param, HOIST)


def until_enabled(rig: Rig, seconds: float = 5.0) -> None:
    rig.drive.enable()
    for _ in range(round(seconds / 0.5)):
        rig.ticks(0.5)
        if rig.drive.state is DriveState.ENABLED:
            return
    raise AssertionError(f"not enabled: {rig.drive.diagnostics()}")


def test_a_target_set_once_is_reached(rig):
    until_enabled(rig)
    rig.drive.set_target_position(TARGET)
    assert any(rig.ticks(3.0))
    assert rig.drive.actual_position == TARGET and rig.drive.target_reached


def test_a_target_set_on_every_tick_is_never_reported_reached(rig):
    until_enabled(rig)
    reached = rig.ticks(3.0, lambda: rig.drive.set_target_position(TARGET))
    assert rig.drive.actual_position == TARGET, "the drive did get there"
    assert not any(reached), "but target_reached never held: each call starts a new move"


def test_after_a_disable_the_target_is_handed_over_again_by_itself(rig):
    until_enabled(rig)
    rig.drive.set_target_position(TARGET)
    assert any(rig.ticks(3.0))
    rig.drive.disable()
    rig.ticks(0.3)
    assert not rig.drive.target_reached
    until_enabled(rig)
    assert any(rig.ticks(1.0))


def test_after_a_loss_the_target_is_forgotten_until_set_again(rig):
    until_enabled(rig)
    rig.drive.set_target_position(TARGET)
    assert any(rig.ticks(3.0))
    rig.lose()
    assert rig.drive.wanted_state is WantedState.DISABLED
    rig.restore()
    for _ in range(10):  # back DISABLED until enabled again
        rig.ticks(0.5)
        if rig.drive.state is not DriveState.OFFLINE:
            break
    assert rig.drive.state is DriveState.DISABLED
    until_enabled(rig)
    assert not any(rig.ticks(1.0)), "a lost drive forgot its target"
    rig.drive.set_target_position(TARGET)
    assert any(rig.ticks(3.0))


def test_commands_and_readings_of_another_mode_are_refused(rig):
    drive = rig.drive
    with pytest.raises(WrongModeError, match=r"set_velocity\(\) needs mode.*'velocity'"):
        drive.set_velocity(100.0)
    with pytest.raises(WrongModeError, match="set_target_torque"):
        drive.set_target_torque(10)
    with pytest.raises(WrongModeError, match="actual_torque"):
        drive.actual_torque
    assert drive.operating_mode is OperatingMode.POSITION


def test_a_target_in_metres_reaches_the_drive_in_counts_and_reads_back_in_metres(hoist_rig):
    until_enabled(hoist_rig)
    drive = hoist_rig.drive
    speeds = []

    def watch() -> None:
        speeds.append(drive.actual_velocity_mps)

    drive.set_target_position_m(0.25)  # 25 motor turns
    assert any(hoist_rig.ticks(4.0, watch))
    print(f"{type(drive).__name__}: target {hoist_rig.received_target()} counts, at {drive.actual_position} "
          f"= {drive.actual_position_m:.6f} m, top speed {max(speeds):.3f} m/s")
    assert hoist_rig.received_target() == 25 * 4096  # 0.25 m at 0.01 m a motor turn
    assert drive.actual_position_m == pytest.approx(0.25, abs=0.3 / 30 / 4096)  # within a count
    assert drive.actual_position_rad == pytest.approx(0.25 / 0.3 * 2 * math.pi, rel=1e-4)  # of the drum
    # The model's velocity in position mode is motor rpm by counts_per_revolution, as the drive's is.
    assert 0.3 * HOIST_TOP_SPEED_MPS < max(speeds) <= HOIST_TOP_SPEED_MPS * 1.05
    drive.set_target_position_rad(-math.pi)  # half a drum turn below the start
    assert any(hoist_rig.ticks(4.0))
    assert hoist_rig.received_target() == -15 * 4096 and drive.actual_position_m == pytest.approx(-0.15, abs=1e-5)


def test_a_conversion_the_units_table_does_not_give_is_refused_alike(rig):
    drive = rig.drive  # no units table: raw counts only
    with pytest.raises(UnitsError, match=r"set_target_position_m\(\) needs units.wheel_radius_m or units.lead_m_per_revolution"):
        drive.set_target_position_m(1.0)
    with pytest.raises(UnitsError, match="actual_position_rad needs units.counts_per_revolution"):
        drive.actual_position_rad
    with pytest.raises(WrongModeError, match=r"set_velocity\(\) needs mode"):
        drive.set_velocity_radps(1.0)  # a scaled command keeps the raw one's mode check
    assert drive.actual_position == 0


# --- the model's own controls ------------------------------------------------------------------


@pytest.mark.parametrize("direction", [1, -1])
def test_a_wheel_speed_in_m_per_s_is_the_motor_rpm_the_geometry_gives(direction):
    units = DriveUnits(gear_ratio=10.0, wheel_radius_m=0.08, direction=direction)
    drive = ModelDrive("wheel", units=units, acceleration_rpm_s=1e6, enable_writes=0)
    drive.enable()
    drive.set_velocity_mps(0.5)
    motor_rpm = direction * 0.5 / 0.08 / (2 * math.pi) * 60 * 10.0
    assert drive.velocity_setpoint == pytest.approx(motor_rpm)
    drive.write()
    assert drive.actual_velocity == pytest.approx(motor_rpm)
    assert drive.actual_velocity_mps == pytest.approx(0.5) and drive.actual_velocity_radps == pytest.approx(0.5 / 0.08)
    drive.set_velocity_radps(-2 * math.pi)  # the wheel backwards, a turn a second
    assert drive.velocity_setpoint == pytest.approx(-direction * 600.0)
    with pytest.raises(ValueError, match="model drive 'wheel': velocity command must be a finite number"):
        drive.set_velocity_mps(math.nan)


def test_a_bad_units_table_is_refused_naming_the_key():
    with pytest.raises(ValueError, match=r"model drive 'hoist': units.direction must be 1 or -1, got 2"):
        ModelDrive("hoist", mode="position", units=DriveUnits(direction=2))




def test_velocity_follows_within_the_acceleration_and_a_loss_forgets_the_command():
    drive = ModelDrive("wheel", acceleration_rpm_s=1000.0, tick_s=0.02)
    drive.enable()
    drive.set_velocity(100.0)
    states = []
    for _ in range(10):
        drive.write()
        states.append(drive.state)
    assert states[:2] == [DriveState.ENABLING, DriveState.ENABLED]
    assert drive.actual_velocity == pytest.approx(100.0)  # 20 rpm a write, 8 writes enabled
    drive.online = False
    assert drive.state is DriveState.OFFLINE and drive.losses == 1
    drive.online = True
    assert drive.state is DriveState.DISABLED and drive.velocity_setpoint == 0.0


def test_a_first_order_lag_and_a_stuck_axle():
    drive = ModelDrive("wheel", acceleration_rpm_s=1e6, time_constant_s=0.1, enable_writes=0)
    drive.enable()
    drive.set_velocity(100.0)
    drive.write()
    assert drive.actual_velocity == pytest.approx(20.0)  # 0.02 s of a 0.1 s time constant
    drive.stuck = True
    drive.write()
    assert drive.actual_velocity == pytest.approx(20.0)


def test_a_fault_holds_until_reset_and_torque_mode_reports_its_command():
    drive = ModelDrive("winch", mode="torque", enable_writes=0)
    drive.enable()
    drive.set_target_torque(250)
    drive.write()
    assert drive.actual_torque == 250
    drive.inject_fault("overcurrent", code=0x2310)
    drive.write()
    assert drive.state is DriveState.FAULT and drive.fault.code == 0x2310
    assert drive.actual_torque == 0
    drive.reset_fault()
    drive.write()
    assert drive.state is DriveState.ENABLED and drive.fault is None


def test_the_model_battery_reports_what_the_test_sets():
    battery = ModelBattery(state_of_charge=55.0, voltage=47.5)
    battery.read()
    assert (battery.online, battery.state_of_charge, battery.voltage) == (True, 55.0, 47.5)
    battery.online = False
    battery.state_of_charge = 10.0
    assert not battery.online and battery.state_of_charge == 10.0 and battery.reads == 1
