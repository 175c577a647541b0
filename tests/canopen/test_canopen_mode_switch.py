"""Mode switches as real drives need them, against a simulated drive told to behave as each kind does.

Drives differ here, and a driver must work with all of them. A mode is in force only once 0x6061
shows it (a servo drive manual's page on object 6060h says so, and that a change while enabled
is allowed only at standstill); meanwhile 0x6061 may show 0 ("no mode change / no mode assigned")
or a negative, manufacturer specific value (Synapticon's 0x6061 page lists both), and some drives
refuse a new 0x6060 while the halt bit is set. A fault is reset by a rising edge of controlword
bit 7 (CiA 402 part 2, transition 15), though some drives also take bit 7 held high.
"""

from __future__ import annotations

import struct
import time

import can
import canopen
import pytest

from drivers.base import DriverError, DriveState, WantedState, WrongModeError
from drivers.canopen.cia402 import Cia402State
from drivers.canopen.drive import Cia402Drive
from drivers.canopen.settings import DRIVE_EDS, Cia402DriveSettings, Cia402Mode, packaged_eds
from drivers.canopen.sim import SimulatedCia402Drive
from tests.support import time_factor

from .conftest import SYNC_TIMEOUT_PERIODS, TickLoop, received_frames
from .wire import Wire

NODE = 10
FACTOR = time_factor()
ANSWER_S = 1.0 * FACTOR
HALT = 1 << 8
FAULT_RESET = 1 << 7
BEHAVIOURS = {
    "standard": {},
    "refuses a change while halted": {"refuses_mode_change_while_halted": True},
    "shows -1 during a change": {"mode_display_delay_s": 0.4},
    "resets a fault on a level": {"fault_reset_needs_edge": False},
}


def switching_drive(simulation, network, open_drive, sim_options=None, **settings):
    options = {"sync_timeout_periods": SYNC_TIMEOUT_PERIODS, **(sim_options or {})}
    sim = simulation.add(SimulatedCia402Drive(NODE, **options))
    settings.setdefault("cycle_period_ms", 20)
    settings.setdefault("mode_switch_timeout_s", 3.0 * FACTOR)
    settings.setdefault("mode_of_operation", "velocity")
    drive = open_drive(node_id=NODE, **settings)
    loop = TickLoop(network, [drive])
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 25)
    return sim, drive, loop


def rpdos(raw_bus) -> list[tuple[int, int, int]]:
    """(controlword, target velocity, 0x6060) of every RPDO the driver sent since the last call."""
    return [struct.unpack("<Hib", bytes(f.data)) for f in received_frames(raw_bus) if f.arbitration_id == 0x200 + NODE]


def test_set_mode_switches_between_profile_and_cyclic_velocity_and_the_command_carries_over(
    simulation, network, open_drive
):
    sim, drive, loop = switching_drive(simulation, network, open_drive)
    drive.set_velocity(300.0)
    loop.run_until(lambda: abs(drive.actual_velocity - 300.0) < 5.0, 100)
    drive.set_mode("cyclic_velocity")
    assert drive.mode_switching and drive.cia402_mode is Cia402Mode.PROFILE_VELOCITY
    loop.run_until(lambda: not drive.mode_switching, 50)
    assert drive.cia402_mode is Cia402Mode.CYCLIC_VELOCITY and drive.mode_display == 9 and sim.mode == 9
    for _ in range(10):
        loop.tick()
    drive.read()
    assert drive.actual_velocity == pytest.approx(300.0, abs=5.0)  # the same 0x60FF, the same meaning
    drive.set_mode(Cia402Mode.PROFILE_VELOCITY)
    loop.run_until(lambda: not drive.mode_switching, 50)
    assert sim.mode == 3 and drive.last_error is None


def test_set_mode_refuses_a_mode_the_pdos_do_not_carry(simulation, network, open_drive):
    sim, drive, loop = switching_drive(simulation, network, open_drive)
    with pytest.raises(WrongModeError, match=r"node 10.*set_mode\('cyclic_position'\).*'velocity' modes.*needs a mode_of_operation of its own"):
        drive.set_mode("cyclic_position")
    with pytest.raises(ValueError, match="homing is started with start_homing"):
        drive.set_mode(6)
    without_period = Cia402Drive(network, Cia402DriveSettings(node_id=11))
    with pytest.raises(DriverError, match=r"set_mode\(9\) needs cycle_period_ms"):
        without_period.set_mode(9)
    assert not drive.mode_switching and sim.mode == 3


def test_the_halt_bit_is_cleared_before_each_mode_change_and_set_again_after(simulation, network, open_drive, raw_bus):
    sim, drive, loop = switching_drive(simulation, network, open_drive,
                                       sim_options={"refuses_mode_change_while_halted": True})
    drive.set_velocity(300.0)
    drive.set_halt(True)
    loop.run_until(lambda: drive.actual_velocity == 0.0, 100)  # profile velocity: halt stops it
    received_frames(raw_bus)
    loop.tick()
    drive.set_mode("cyclic_velocity")
    loop.run_until(lambda: not drive.mode_switching, 50)
    drive.set_mode("velocity")
    loop.run_until(lambda: not drive.mode_switching, 50)
    for _ in range(3):
        loop.tick()
    sent = rpdos(raw_bus)
    changes = [index for index in range(1, len(sent)) if sent[index][2] != sent[index - 1][2]]
    shown = " ".join(f"{controlword:04X}/{mode}" for controlword, _, mode in sent)
    print(f"controlword/0x6060 per RPDO: {shown}")
    assert [sent[index][2] for index in changes] == [9, 3], shown
    for index in changes:
        # The RPDO with the new mode and the one before it have halt clear.
        assert not sent[index][0] & HALT and not sent[index - 1][0] & HALT, shown
    assert sent[0][0] & HALT and sent[-1][0] & HALT  # halted before, and again after
    assert sim.mode == 3 and sim.mode_changes_refused == 0 and drive.halted
    loop.run_until(lambda: drive.actual_velocity == 0.0, 100)  # cyclic velocity has no halt; now it stops again


def test_a_master_that_changes_mode_while_halted_is_refused_by_such_a_drive(simulation, channel, other_master):
    sim = simulation.add(SimulatedCia402Drive(NODE, refuses_mode_change_while_halted=True,
                                              missed_targets_limit=10_000, sync_timeout_periods=10_000))
    node = other_master.add_node(NODE, packaged_eds(DRIVE_EDS))
    node.sdo.RESPONSE_TIMEOUT = ANSWER_S
    wire = Wire(can.Bus(interface="virtual", channel=channel))
    try:
        wire.nmt(0x01, NODE)
        for controlword in (0x06, 0x07, 0x0F | HALT):
            wire.send(0x200 + NODE, struct.pack("<Hi", controlword, 0))
        with pytest.raises(canopen.SdoAbortedError) as refused:
            node.sdo.download(0x6060, 0, struct.pack("<b", 9))
        assert refused.value.code == 0x08000022  # CiA 301: not now, because of the device's state
        assert struct.unpack("<b", node.sdo.upload(0x6061, 0))[0] == 3
        node.sdo.download(0x6040, 0, struct.pack("<H", 0x0F))  # halt cleared: now it is taken
        node.sdo.download(0x6060, 0, struct.pack("<b", 9))
        assert struct.unpack("<b", node.sdo.upload(0x6061, 0))[0] == 9
        assert sim.mode_changes_refused == 1
    finally:
        wire.close()


def test_a_mode_display_of_minus_one_during_the_change_is_waited_out(simulation, network, open_drive):
    sim, drive, loop = switching_drive(simulation, network, open_drive, sim_options={"mode_display_delay_s": 0.6})
    drive.set_mode("cyclic_velocity")
    started = time.monotonic()
    shown: list[int | None] = []
    loop.run_until(lambda: not drive.mode_switching, 200, decide=lambda: shown.append(drive.mode_display))
    took = time.monotonic() - started
    print(f"0x6061 during the switch: {sorted(set(s for s in shown if s is not None))}; done after {took:.2f} s")
    assert -1 in shown and took >= 0.6
    assert drive.mode_display == 9 and drive.cia402_mode is Cia402Mode.CYCLIC_VELOCITY
    assert drive.last_error is None and drive.state is DriveState.ENABLED


def test_a_mode_change_not_shown_in_time_is_given_up_and_the_drive_disabled(simulation, network, open_drive, raw_bus):
    sim, drive, loop = switching_drive(simulation, network, open_drive, sim_options={"mode_display_delay_s": 2.0},
                                       mode_switch_timeout_s=0.5)
    drive.set_velocity(200.0)
    received_frames(raw_bus)
    drive.set_mode("cyclic_velocity")
    loop.run_until(lambda: not drive.mode_switching, 100)
    print(drive.last_error)
    assert "node 10" in drive.last_error
    assert "mode switch to 9 (cyclic synchronous velocity) not shown in 0x6061 within mode_switch_timeout_s = 0.5 s" in drive.last_error
    assert "it shows -1" in drive.last_error and "asked for 3 (profile velocity) again" in drive.last_error
    assert drive.cia402_mode is Cia402Mode.PROFILE_VELOCITY
    assert drive.wanted_state is WantedState.DISABLED and drive.velocity_command == 0.0
    loop.tick()
    assert rpdos(raw_bus)[-1][2] == 3
    loop.run_until(lambda: drive.state is DriveState.DISABLED, 50)


def controlwords(raw_bus) -> list[int]:
    return [controlword for controlword, _, _ in rpdos(raw_bus)]


@pytest.mark.parametrize("needs_edge", [True, False], ids=["edge", "level"])
def test_a_simulated_drive_resets_a_fault_on_an_edge_or_also_on_a_level(simulation, channel, needs_edge):
    sim = simulation.add(SimulatedCia402Drive(NODE, fault_reset_needs_edge=needs_edge))
    wire = Wire(can.Bus(interface="virtual", channel=channel))
    try:
        wire.nmt(0x01, NODE)
        wire.send(0x200 + NODE, struct.pack("<Hi", FAULT_RESET, 0))  # bit 7 held high from before the fault
        mark = wire.mark()
        wire.sync()
        assert wire.wait_for(lambda m: m.arbitration_id == 0x180 + NODE, ANSWER_S, mark) is not None  # taken
        sim.inject_fault(0x2310)
        for _ in range(3):
            wire.send(0x200 + NODE, struct.pack("<Hi", FAULT_RESET, 0))
            mark = wire.mark()
            wire.sync()
            assert wire.wait_for(lambda m: m.arbitration_id == 0x180 + NODE, ANSWER_S, mark) is not None
        assert sim.cia402_state is (Cia402State.FAULT if needs_edge else Cia402State.SWITCH_ON_DISABLED)
        wire.send(0x200 + NODE, struct.pack("<Hi", 0x00, 0))
        wire.send(0x200 + NODE, struct.pack("<Hi", FAULT_RESET, 0))  # the rising edge: both reset
        mark = wire.mark()
        wire.sync()
        assert wire.wait_for(lambda m: m.arbitration_id == 0x180 + NODE, ANSWER_S, mark) is not None
        assert sim.cia402_state is Cia402State.SWITCH_ON_DISABLED
    finally:
        wire.close()


@pytest.mark.parametrize("needs_edge", [True, False], ids=["edge", "level"])
def test_the_driver_resets_a_fault_by_an_edge_also_after_a_mode_switch_and_twice_in_a_row(
    simulation, network, open_drive, raw_bus, needs_edge
):
    sim, drive, loop = switching_drive(simulation, network, open_drive, sim_options={"fault_reset_needs_edge": needs_edge})
    drive.set_mode("cyclic_velocity")
    loop.run_until(lambda: not drive.mode_switching, 50)
    sim.fault_cause_present = True  # the first reset will not take
    sim.inject_fault(0x4310)
    loop.run_until(lambda: drive.state is DriveState.FAULT, 20)
    received_frames(raw_bus)
    drive.reset_fault()
    loop.tick()  # bit 7 goes up: the drive stays in FAULT
    drive.reset_fault()  # asked again at once, with bit 7 still up in the last controlword
    sim.fault_cause_present = False
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 30)
    sent = controlwords(raw_bus)
    print("controlwords: " + " ".join(f"{c:04X}" for c in sent))
    rising = [index for index in range(1, len(sent)) if sent[index] & FAULT_RESET and not sent[index - 1] & FAULT_RESET]
    assert sent[0] == FAULT_RESET and len(rising) == 1  # the second reset came after bit 7 fell
    assert sent[1] & FAULT_RESET == 0
    assert sim.cia402_state is Cia402State.OPERATION_ENABLED and drive.cia402_mode is Cia402Mode.CYCLIC_VELOCITY


@pytest.mark.timeout(120)
@pytest.mark.parametrize("behaviour", list(BEHAVIOURS))
def test_the_driver_works_against_each_kind_of_drive(simulation, network, open_drive, behaviour):
    """Halt, a mode change each way, homing (its own two changes), a fault and its reset."""
    sim, drive, loop = switching_drive(simulation, network, open_drive, sim_options=BEHAVIOURS[behaviour],
                                       mode_of_operation="cyclic_velocity", homing_method=37, home_offset=100)
    drive.set_velocity(200.0)
    loop.run_until(lambda: abs(drive.actual_velocity - 200.0) < 5.0, 100)
    drive.set_mode("velocity")
    loop.run_until(lambda: not drive.mode_switching, 150)
    drive.set_halt(True)
    loop.run_until(lambda: drive.actual_velocity == 0.0, 100)
    drive.set_mode("cyclic_velocity")  # while halted: the halt bit goes down first
    loop.run_until(lambda: not drive.mode_switching, 150)
    drive.set_halt(False)
    loop.run_until(lambda: abs(drive.actual_velocity - 200.0) < 5.0, 100)  # no halt in cyclic modes
    drive.start_homing()
    loop.run_until(lambda: not drive.homing_in_progress, 200)
    loop.run_until(lambda: not drive.mode_switching, 150)
    assert drive.homing_attained, drive.last_error
    assert drive.actual_position == pytest.approx(100, abs=50)  # homed, and driving on since
    sim.inject_fault(0x2310)
    loop.run_until(lambda: drive.state is DriveState.FAULT, 20)
    drive.reset_fault()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 50)
    loop.run_until(lambda: abs(drive.actual_velocity - 200.0) < 5.0, 100)
    print(f"{behaviour}: ok, mode {drive.mode_display}, mode changes refused {sim.mode_changes_refused}")
    assert drive.last_error is None and sim.mode == 9 and sim.mode_changes_refused == 0
