"""Profile position and profile torque modes of the CiA 402 driver against the simulated drive."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.base import DriverError, DriveState
from drivers.canopen.cia402 import NEW_SETPOINT_BIT, Cia402State
from drivers.canopen.drive import Cia402Drive, WrongModeError
from drivers.canopen.settings import DRIVE_EDS, Cia402DriveSettings, OperatingMode, packaged_eds
from drivers.canopen.sim import SimulatedCia402Drive
from drivers.config import ConfigError, settings_from_mapping

from .conftest import THIRD_PARTY_EDS, TickLoop

NODE = 6


def enabled_drive(simulation, network, open_drive, mode):
    sim = simulation.add(SimulatedCia402Drive(NODE))
    cyclic = isinstance(mode, str) and mode.startswith("cyclic")
    drive = open_drive(node_id=NODE, mode_of_operation=mode, **({"cycle_period_ms": 20} if cyclic else {}))
    loop = TickLoop(network, [drive])
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 15)
    return sim, drive, loop


def test_position_mode_moves_to_the_target_and_reports_target_reached(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(simulation, network, open_drive, "position")
    assert sim.mode == 1 and drive.mode_display == 1
    assert drive.actual_position == 0
    sent: list[int] = []

    def record_controlword() -> None:
        sent.append(drive.diagnostics()["controlword"]["value"])

    drive.set_target_position(20)
    assert not drive.target_reached
    # A triangular move of 20 units at 6000/s² is about 0.9 s; 150 ticks (3 s) leave room.
    ticks = loop.run_until(lambda: drive.target_reached, 150, decide=record_controlword)
    assert abs(drive.actual_position - 20) <= sim.position_window
    assert sim.position_target == 20
    assert ticks > 5, "the move cannot be instantaneous"
    loop.run_until(lambda: drive.actual_position == 20, 25, decide=record_controlword)
    assert drive.target_reached
    # The handshake: bit 4 went up once and came down again after the acknowledge.
    edges = [
        index for index in range(1, len(sent))
        if sent[index] & NEW_SETPOINT_BIT and not sent[index - 1] & NEW_SETPOINT_BIT
    ]
    assert len(edges) == 1
    loop.tick()
    drive.read()
    assert not drive.diagnostics()["controlword"]["value"] & NEW_SETPOINT_BIT
    assert not sim.setpoint_acknowledged
    # Velocity actual stays available on the second TPDO: it moved, and it is at rest now.
    assert drive.actual_velocity == 0.0


def test_position_mode_takes_a_new_target_and_goes_back(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(simulation, network, open_drive, 1)
    drive.set_target_position(10)
    loop.run_until(lambda: drive.target_reached, 150)
    speeds: list[float] = []
    drive.set_target_position(-5)
    loop.run_until(lambda: drive.actual_position == -5 and drive.target_reached, 150,
                   decide=lambda: speeds.append(drive.actual_velocity))
    assert min(speeds) < 0, "moving back shows a negative velocity actual"


def test_position_mode_holds_the_target_until_enabled(simulation, network, open_drive):
    sim = simulation.add(SimulatedCia402Drive(NODE))
    drive = open_drive(node_id=NODE, mode_of_operation="position")
    loop = TickLoop(network, [drive])
    drive.set_target_position(8)
    for _ in range(5):
        loop.tick()
    assert sim.position_target is None and sim.position == 0.0
    drive.enable()
    loop.run_until(lambda: drive.actual_position == 8 and drive.target_reached, 150)


def test_torque_mode_reports_the_commanded_torque_as_actual(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(simulation, network, open_drive, "torque")
    assert sim.mode == 4 and drive.mode_display == 4
    drive.set_target_torque(250)
    loop.run_until(lambda: drive.actual_torque == 250, 20)
    assert sim.target_torque == 250
    # The simulated load: 2 rpm per per mille, so the speed heads for 500 rpm.
    loop.run_until(lambda: drive.actual_velocity > 250.0, 100)
    drive.disable()
    loop.run_until(lambda: drive.state is DriveState.DISABLED and drive.actual_torque == 0, 20)
    assert sim.target_torque == 0


def test_wrong_mode_use_is_refused(simulation, network, open_drive):
    simulation.add(SimulatedCia402Drive(NODE))
    velocity = open_drive(node_id=NODE)
    assert velocity.operating_mode is OperatingMode.VELOCITY
    with pytest.raises(WrongModeError, match=r"set_target_position\(\) needs mode_of_operation 'position'.*'velocity'"):
        velocity.set_target_position(10)
    with pytest.raises(WrongModeError, match="set_target_torque"):
        velocity.set_target_torque(100)
    for name in ("actual_position", "actual_torque", "target_reached"):
        with pytest.raises(WrongModeError, match=name):
            getattr(velocity, name)
    position = Cia402Drive(network, Cia402DriveSettings(node_id=NODE, mode_of_operation="position"))
    with pytest.raises(WrongModeError, match=r"set_velocity\(\) needs mode_of_operation 'velocity'"):
        position.set_velocity(100.0)
    with pytest.raises(WrongModeError, match="actual_torque"):
        position.actual_torque
    torque = Cia402Drive(network, Cia402DriveSettings(node_id=NODE, mode_of_operation=4))
    with pytest.raises(WrongModeError, match="target_reached"):
        torque.target_reached
    with pytest.raises(ValueError, match="target torque must be -32768..32767, got 40000"):
        torque.set_target_torque(40000)
    with pytest.raises(ValueError, match="target position must be a finite number"):
        position.set_target_position(float("nan"))


@pytest.mark.parametrize("mode", [2, 0, "speed", 3.0, True])
def test_bad_mode_in_settings_is_refused_naming_it(mode):
    where = "cart.toml [drives.left]"
    with pytest.raises(ConfigError, match=r"cart.toml \[drives.left\]: mode_of_operation: ") as error:
        settings_from_mapping(Cia402DriveSettings, {"node_id": 3, "mode_of_operation": mode}, where)
    assert error.value.key == "mode_of_operation"
    assert repr(mode) in str(error.value)


def test_bad_mode_given_straight_to_the_driver_is_refused(network):
    with pytest.raises(DriverError, match=r"node 3.*mode_of_operation.*got 7"):
        Cia402Drive(network, Cia402DriveSettings(node_id=3, mode_of_operation=7))


def test_mode_names_and_numbers_agree():
    for value, mode, number in (
        ("position", OperatingMode.POSITION, 1), (1, OperatingMode.POSITION, 1),
        ("velocity", OperatingMode.VELOCITY, 3), (3, OperatingMode.VELOCITY, 3),
        ("torque", OperatingMode.TORQUE, 4), (4, OperatingMode.TORQUE, 4),
        ("cyclic_position", OperatingMode.POSITION, 8), (8, OperatingMode.POSITION, 8),
        ("cyclic_velocity", OperatingMode.VELOCITY, 9), (9, OperatingMode.VELOCITY, 9),
        ("cyclic_torque", OperatingMode.TORQUE, 10), (10, OperatingMode.TORQUE, 10),
    ):
        settings = settings_from_mapping(
            Cia402DriveSettings, {"node_id": 3, "mode_of_operation": value, "cycle_period_ms": 20}, "test"
        )
        assert (settings.operating_mode, settings.mode_number) == (mode, number)
        assert settings.cia402_mode.number == number and settings.cia402_mode.family is mode
        assert settings.cia402_mode.cyclic == (number >= 8)


def mapped_objects(sim: SimulatedCia402Drive, mapping_index: int) -> list[int]:
    """The object indices the master mapped into a PDO of the simulated drive."""
    count = sim.node.get_data(mapping_index, 0)[0]
    return [
        int.from_bytes(sim.node.get_data(mapping_index, subindex), "little") >> 16
        for subindex in range(1, count + 1)
    ]


@pytest.mark.parametrize(
    "mode, rpdo, tpdo, second_tpdo",
    [
        (3, [0x6040, 0x60FF, 0x6060], [0x6041, 0x606C, 0x6061], []),
        ("position", [0x6040, 0x607A, 0x6060], [0x6041, 0x6064, 0x6061], [0x606C]),
        ("torque", [0x6040, 0x6071, 0x6060], [0x6041, 0x6077, 0x6061], [0x606C]),
        # Cyclic synchronous: the same objects; cyclic velocity also reports position actual.
        ("cyclic_position", [0x6040, 0x607A, 0x6060], [0x6041, 0x6064, 0x6061], [0x606C]),
        ("cyclic_velocity", [0x6040, 0x60FF, 0x6060], [0x6041, 0x606C, 0x6061], [0x6064]),
        ("cyclic_torque", [0x6040, 0x6071, 0x6060], [0x6041, 0x6077, 0x6061], [0x606C]),
    ],
)
def test_mapping_by_mode(simulation, network, open_drive, mode, rpdo, tpdo, second_tpdo):
    sim, drive, loop = enabled_drive(simulation, network, open_drive, mode)
    assert sim.cia402_state is Cia402State.OPERATION_ENABLED
    assert mapped_objects(sim, 0x1600) == rpdo
    assert mapped_objects(sim, 0x1A00) == tpdo
    assert mapped_objects(sim, 0x1A01) == second_tpdo


def test_position_mode_works_with_a_third_party_eds(simulation, network, open_drive):
    sim = simulation.add(SimulatedCia402Drive(NODE, THIRD_PARTY_EDS))
    drive = open_drive(node_id=NODE, eds_path=THIRD_PARTY_EDS, mode_of_operation="position")
    loop = TickLoop(network, [drive])
    drive.enable()
    drive.set_target_position(12)
    loop.run_until(lambda: drive.actual_position == 12 and drive.target_reached, 150)
    assert sim.position_target == 12


def test_an_eds_without_the_mode_objects_is_refused_naming_them(simulation, network, tmp_path):
    text = Path(packaged_eds(DRIVE_EDS)).read_text()
    start = text.index("[607A]")
    without_target_position = text[:start] + text[text.index("[", start + 1):]
    eds = tmp_path / "no_target_position.eds"
    eds.write_text(without_target_position)
    simulation.add(SimulatedCia402Drive(NODE))
    drive = Cia402Drive(
        network, Cia402DriveSettings(node_id=NODE, eds_path=str(eds), mode_of_operation="position")
    )
    with pytest.raises(DriverError, match=r"no_target_position.eds.*lacks .*0x607A.* for position mode"):
        drive.open()


@pytest.mark.timeout(30)
def test_a_lost_drive_in_position_mode_forgets_its_target(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(simulation, network, open_drive, "position")
    drive.set_target_position(400)  # far: still moving when the heartbeat stops
    loop.run_until(lambda: drive.actual_velocity > 100.0, 100)
    sim.stop_heartbeat()
    loop.run_until(lambda: drive.state is DriveState.OFFLINE, 50)
    loop.tick()
    loop.tick()
    assert sim.cia402_state is Cia402State.SWITCH_ON_DISABLED
    assert sim.position_target is None
    sim.resume_heartbeat()
    loop.run_until(lambda: drive.state is DriveState.DISABLED, 100)
    loop.run_until(lambda: drive.actual_velocity == 0.0, 100)
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 15)
    held = drive.actual_position
    for _ in range(10):  # enabled again, but no set-point was handed over: it holds
        loop.tick()
    drive.read()
    assert drive.actual_position == held and sim.position_target is None
    assert not drive.target_reached


def test_position_mode_resumes_its_target_after_quick_stop_and_enable(simulation, network, open_drive):
    sim, drive, loop = enabled_drive(simulation, network, open_drive, "position")
    drive.set_target_position(60)
    loop.run_until(lambda: drive.actual_velocity > 100.0, 100)
    drive.quick_stop()
    loop.run_until(lambda: drive.state is DriveState.QUICK_STOP and drive.actual_velocity == 0.0, 50)
    assert not drive.target_reached and drive.actual_position < 60
    drive.enable()
    loop.run_until(lambda: drive.actual_position == 60 and drive.target_reached, 200)
