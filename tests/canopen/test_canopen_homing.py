"""Homing mode (6) of the CiA 402 driver against the simulated drive, and python canopen's own homing.

The homing methods are written out below from the standard's descriptions (CiA 402 part 2 /
IEC 61800-7-201 homing methods; the table in the Bonfiglioli ACTIVE Cube "Application manual
Positioning", 5.2 "Overview Table of Homing Types"; the Synapticon SOMANET homing page and the KEB
COMBIVERT F6 manual for 35 / 37), and where each must leave the axle is derived from them here,
not taken from the simulator's own table.
"""

from __future__ import annotations

import time

import pytest
from canopen.profiles.p402 import BaseNode402

from drivers.base import DriverError, DriveState, WantedState
from drivers.canopen.drive import Cia402Drive
from drivers.canopen.settings import DRIVE_EDS, Cia402DriveSettings, packaged_eds
from drivers.canopen.sim import SimulatedCia402Drive
from tests.support import time_factor

from .conftest import SYNC_TIMEOUT_PERIODS, TickLoop

NODE = 8
FACTOR = time_factor()
COUNTS_PER_REVOLUTION = 100  # the simulated drive's counts per motor turn
SPEEDS = (600, 60)  # 0x6099: 1000 counts/s seeking the switch, 100 counts/s approaching its edge
HOME_OFFSET = -25
EDGE = 500  # where the switch changes state, in the drive's counts of power-on

# Homing methods on a switch (no index pulse): the switch, the side of its edge where it is active,
# and which change of its signal is the home position. The approach to that edge is therefore
# from the side where the switch is active for a "falling" edge, from the other side for a "rising" one.
SWITCH_METHODS: dict[int, tuple[str, str, str]] = {
    17: ("negative limit switch", "below", "falling"),
    18: ("positive limit switch", "above", "falling"),
    19: ("positive home switch", "above", "falling"),
    20: ("positive home switch", "above", "rising"),
    21: ("negative home switch", "below", "falling"),
    22: ("negative home switch", "below", "rising"),
}
# 35 (obsolete) and 37: the current position is the home position; no motion.
CURRENT_POSITION_METHODS = (35, 37)


def approach_direction(side: str, edge: str) -> int:
    """+1 / -1: the direction of travel in which the switch shows the method's edge."""
    leaving_active_side = edge == "falling"
    toward_positive_leaves = side == "below"
    return 1 if leaving_active_side == toward_positive_leaves else -1


def switch_options(method: int) -> dict[str, float]:
    switch, side, _ = SWITCH_METHODS[method]
    edge = -EDGE if switch.startswith("negative limit") else EDGE
    key = {"negative limit switch": "negative_limit_position", "positive limit switch": "positive_limit_position"}.get(
        switch, "home_switch_position")
    return {key: float(edge)}


def homing_drive(simulation, network, open_drive, method, sim_options=None, mode="position", **settings):
    options = {"counts_per_revolution": COUNTS_PER_REVOLUTION, "sync_timeout_periods": SYNC_TIMEOUT_PERIODS}
    options.update(sim_options or {})
    sim = simulation.add(SimulatedCia402Drive(NODE, **options))
    settings.setdefault("homing_speeds", SPEEDS)
    settings.setdefault("homing_acceleration", 6000)
    settings.setdefault("home_offset", HOME_OFFSET)
    settings.setdefault("homing_timeout_s", 10.0 * FACTOR)
    if mode.startswith("cyclic"):
        settings.setdefault("cycle_period_ms", 20)
    drive = open_drive(node_id=NODE, mode_of_operation=mode, homing_method=method, **settings)
    loop = TickLoop(network, [drive])
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 25)
    return sim, drive, loop


def home(drive, loop, max_ticks=600, decide=None) -> int:
    drive.start_homing()
    assert drive.homing_in_progress and not drive.homing_attained and not drive.homing_error
    ticks = loop.run_until(lambda: not drive.homing_in_progress, max_ticks, decide=decide)
    loop.run_until(lambda: not drive.mode_switching, 100)  # back in the operating mode
    return ticks


@pytest.mark.parametrize("method", CURRENT_POSITION_METHODS)
def test_homing_on_the_current_position_sets_it_to_the_home_offset(simulation, network, open_drive, method):
    sim, drive, loop = homing_drive(simulation, network, open_drive, method,
                                    sim_options={"initial_position": 4321.0})
    assert drive.actual_position == 4321
    ticks = home(drive, loop)
    print(f"method {method}: homed in {ticks} ticks, position {drive.actual_position}")
    assert drive.homing_attained and not drive.homing_error and drive.last_error is None
    assert drive.actual_position == HOME_OFFSET
    assert sim.mechanical_position == 4321.0  # nothing moved
    assert drive.mode_display == 1 and sim.mode == 1  # back in profile position
    # The new origin holds: a move to 0 goes 25 counts forward.
    drive.set_target_position(0)
    loop.run_until(lambda: drive.target_reached, 200)
    assert sim.mechanical_position == pytest.approx(4321 - HOME_OFFSET, abs=1)


def switch_cases():
    for method, (switch, side, _) in SWITCH_METHODS.items():
        edge = -EDGE if switch.startswith("negative limit") else EDGE
        # A start on each side of the edge (for a limit switch, inside its active region is past it).
        beyond = 300.0 if side == "above" else -300.0
        inactive, active = edge - beyond, edge + beyond
        for start, where in ((inactive, "inactive"), (active, "active")):
            yield pytest.param(method, start, id=f"{method}-from-{where}-side")


@pytest.mark.timeout(90)
@pytest.mark.parametrize("method, start", list(switch_cases()))
def test_a_switch_method_homes_at_the_edge_the_standard_names_approached_as_it_says(
    simulation, network, open_drive, method, start
):
    switch, side, edge_kind = SWITCH_METHODS[method]
    options = {"initial_position": start, **switch_options(method)}
    edge = next(iter(switch_options(method).values()))
    sim, drive, loop = homing_drive(simulation, network, open_drive, method, sim_options=options)
    speeds: list[float] = []
    ticks = home(drive, loop, decide=lambda: speeds.append(drive.actual_velocity))
    moving = [speed for speed in speeds if abs(speed) > 1.0]
    direction = approach_direction(side, edge_kind)
    print(f"method {method} ({switch}, {edge_kind} edge) from {start:+.0f}: {ticks} ticks, home at "
          f"{sim.mechanical_position:+.1f} (edge {edge:+.0f}), last moving {moving[-1]:+.0f} rpm, "
          f"approach {'+' if direction > 0 else '-'}")
    assert drive.homing_attained, drive.last_error
    assert sim.mechanical_position == pytest.approx(edge, abs=2.0)  # at the edge (one model step)
    assert (moving[-1] > 0) == (direction > 0), "the edge was approached from the wrong side"
    assert drive.actual_position == HOME_OFFSET
    assert drive.mode_display == 1


def test_homing_that_finds_no_switch_times_out_with_a_clear_error(simulation, network, open_drive):
    sim, drive, loop = homing_drive(simulation, network, open_drive, 19, homing_timeout_s=0.6)
    # No home switch is wired: the drive seeks for ever, and only the host's timeout ends it.
    started = time.monotonic()
    home(drive, loop, max_ticks=200)
    took = time.monotonic() - started
    print(f"timeout after {took:.2f} s: {drive.last_error}")
    assert drive.homing_error and not drive.homing_attained and not drive.homing_in_progress
    assert took >= 0.6
    message = drive.last_error
    assert "'node 8' (node 8)" in message and "method 19" in message and "positive home switch" in message
    assert "not attained within homing_timeout_s = 0.6 s" in message and "homing in progress" in message
    assert drive.mode_display == 1 and drive.state is DriveState.ENABLED  # back, and still enabled
    assert sim.mode == 1


def test_a_homing_error_the_drive_reports_is_a_homing_error(simulation, network, open_drive):
    # Method 20 seeks the home switch moving positive; a positive limit switch comes first.
    sim, drive, loop = homing_drive(simulation, network, open_drive, 20,
                                    sim_options={"positive_limit_position": 200.0})
    home(drive, loop)
    print(drive.last_error)
    assert drive.homing_error and not drive.homing_attained
    assert "reports homing error" in drive.last_error and "method 20" in drive.last_error
    assert drive.mode_display == 1


def test_homing_in_cyclic_position_mode_comes_back_holding_the_new_position(simulation, network, open_drive):
    sim, drive, loop = homing_drive(simulation, network, open_drive, 19, mode="cyclic_position",
                                    sim_options={"home_switch_position": 300.0})

    def track() -> None:  # a cart in cyclic position mode sends a target every tick
        if not drive.homing_in_progress and not drive.mode_switching:
            drive.set_target_position(drive.actual_position)

    home(drive, loop, decide=track)
    assert drive.homing_attained and drive.mode_display == 8
    for _ in range(20):
        loop.tick(track)
    drive.read()
    assert abs(drive.actual_position - HOME_OFFSET) <= 2
    assert sim.fault_code is None and drive.state is DriveState.ENABLED  # no jump, no following error


def test_homing_in_velocity_mode_goes_back_to_velocity_mode(simulation, network, open_drive):
    sim, drive, loop = homing_drive(simulation, network, open_drive, 37, mode="velocity")
    drive.set_velocity(100.0)
    home(drive, loop)
    assert drive.homing_attained and sim.homed and sim.mode == 3 and drive.mode_display == 3
    loop.run_until(lambda: abs(drive.actual_velocity - 100.0) < 5.0, 100)  # the command goes on


def test_disable_during_homing_interrupts_it(simulation, network, open_drive):
    sim, drive, loop = homing_drive(simulation, network, open_drive, 19)  # no switch: seeks for ever
    drive.start_homing()
    for _ in range(5):
        loop.tick()
    drive.disable()
    loop.run_until(lambda: not drive.homing_in_progress, 20)
    assert drive.homing_error and "interrupted" in drive.last_error
    loop.run_until(lambda: drive.state is DriveState.DISABLED and not drive.mode_switching, 50)
    assert sim.mode == 1


def test_a_drive_lost_while_homing_ends_the_homing_with_an_error(simulation, network, open_drive):
    sim, drive, loop = homing_drive(simulation, network, open_drive, 19)  # no switch: seeks for ever
    drive.start_homing()
    for _ in range(5):
        loop.tick()
    assert drive.homing_in_progress
    sim.stop_heartbeat()
    loop.run_until(lambda: drive.state is DriveState.OFFLINE, 50)
    assert drive.homing_error and not drive.homing_in_progress and "lost" in drive.last_error
    sim.resume_heartbeat()
    loop.run_until(lambda: drive.state is DriveState.DISABLED, 150)
    assert drive.wanted_state is WantedState.DISABLED and sim.mode == 1  # the operating mode again


def test_a_lost_drive_forgets_that_it_was_homed(simulation, network, open_drive):
    sim, drive, loop = homing_drive(simulation, network, open_drive, 37)
    home(drive, loop)
    assert drive.homing_attained
    sim.stop_heartbeat()
    loop.run_until(lambda: drive.state is DriveState.OFFLINE, 50)
    assert not drive.homing_attained and not drive.homing_error  # a drive that restarts is not homed


def test_start_homing_needs_an_enabled_drive(simulation, network, open_drive):
    simulation.add(SimulatedCia402Drive(NODE))
    drive = open_drive(node_id=NODE, mode_of_operation="position", homing_method=37)
    with pytest.raises(DriverError, match=r"node 8.*start_homing\(\) needs the drive enabled \(call enable\(\) first"):
        drive.start_homing()
    closed = Cia402Drive(network, Cia402DriveSettings(node_id=9, homing_method=37))
    with pytest.raises(DriverError, match="needs the drive open and online"):
        closed.start_homing()


def test_a_homing_method_the_drive_refuses_fails_open_naming_0x6098(simulation, network):
    simulation.add(SimulatedCia402Drive(NODE))
    drive = Cia402Drive(network, Cia402DriveSettings(node_id=NODE, homing_method=7, heartbeat_timeout_ms=400))
    with pytest.raises(DriverError, match=r"SDO write of 0x6098:00 refused, abort code 0x06090030"):
        drive.open()


def test_an_eds_without_the_homing_objects_is_refused_naming_them(simulation, network, tmp_path):
    text = open(packaged_eds(DRIVE_EDS)).read()
    start = text.index("[6098]")
    eds = tmp_path / "no_homing.eds"
    eds.write_text(text[:start] + text[text.index("[", start + 1):])
    simulation.add(SimulatedCia402Drive(NODE))
    drive = Cia402Drive(network, Cia402DriveSettings(node_id=NODE, eds_path=str(eds), homing_method=37))
    with pytest.raises(DriverError, match=r"no_homing.eds.*lacks 0x6098, which homing_method is written to"):
        drive.open()


# -- python canopen's own CiA 402 master homes the simulated drive ---------------------------------


@pytest.mark.timeout(60)
@pytest.mark.parametrize("method", [37, 19])
def test_python_canopens_base_node_402_homes_the_simulated_drive(simulation, other_master, method):
    sim = simulation.add(SimulatedCia402Drive(NODE, counts_per_revolution=COUNTS_PER_REVOLUTION,
                                              home_switch_position=200.0))
    node = BaseNode402(NODE, packaged_eds(DRIVE_EDS))
    margin = 5 * FACTOR  # its own timeouts are for a drive on a quiet bus, not a loaded test machine
    for name in ("TIMEOUT_SWITCH_STATE_FINAL", "TIMEOUT_SWITCH_STATE_SINGLE", "TIMEOUT_CHECK_TPDO",
                 "TIMEOUT_SWITCH_OP_MODE"):
        setattr(node, name, getattr(BaseNode402, name) * margin)
    other_master.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 0.3 * margin
    node.sdo[0x1017].raw = 100
    assert node.nmt.wait_for_heartbeat(2 * FACTOR) == "PRE-OPERATIONAL"
    node.sdo[0x6098].raw = method
    node.sdo[0x6099][1].raw = SPEEDS[0]
    node.sdo[0x6099][2].raw = SPEEDS[1]
    node.sdo[0x607C].raw = HOME_OFFSET
    node.setup_402_state_machine()
    node.nmt.state = "OPERATIONAL"
    other_master.sync.start(0.02)
    try:
        homed = node.homing(timeout=20 * FACTOR)
        print(f"BaseNode402.homing() with method {method}: {homed}; position {node.sdo[0x6064].raw}, "
              f"mechanical {sim.mechanical_position:.1f}")
        assert homed
        assert node.sdo[0x6064].raw == HOME_OFFSET
        assert node.is_homed()
        if method == 19:
            assert sim.mechanical_position == pytest.approx(200.0, abs=2.0)
    finally:
        other_master.sync.stop()
