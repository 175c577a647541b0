"""Cyclic synchronous position, velocity and torque modes of the CiA 402 driver against the simulated drive.

A target every SYNC, the loop's tick the SYNC producer, the interpolation time period 0x60C2 from
``cycle_period_ms``; the drive faults when targets or SYNCs stop coming, as real drives do. The
mode rules themselves are tables in ``test_canopen_cia402_modes_standard.py``.
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Iterator

import can
import pytest

from drivers.base import DriverError, DriveState
from drivers.canopen.cia402 import Cia402State
from drivers.canopen.drive import Cia402Drive
from drivers.canopen.settings import DRIVE_EDS, Cia402DriveSettings, packaged_eds
from drivers.canopen.sim import SimulatedCia402Drive
from drivers.config import ConfigError, settings_from_mapping
from tests.support import time_factor

from .conftest import SYNC_TIMEOUT_PERIODS, TICK_S, TickLoop
from .wire import Wire

NODE = 7
COUNTS_PER_REVOLUTION = 4096
SYNC_CONTROLLER = 0x8700  # EMCY "sync controller" (CiA 402 part 2; CANopenNode CO_402_ErrorCodes.h)


def cyclic_drive(simulation, network, open_drive, mode="cyclic_position", sim_options=None, **settings):
    options = {"counts_per_revolution": COUNTS_PER_REVOLUTION, "sync_timeout_periods": SYNC_TIMEOUT_PERIODS}
    options.update(sim_options or {})
    sim = simulation.add(SimulatedCia402Drive(NODE, **options))
    settings.setdefault("cycle_period_ms", TICK_S * 1000)
    drive = open_drive(node_id=NODE, mode_of_operation=mode, **settings)
    loop = TickLoop(network, [drive], tick_s=settings["cycle_period_ms"] / 1000.0)
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 25)
    return sim, drive, loop


@pytest.fixture
def wire(channel: str) -> Iterator[Wire]:
    """Every frame on the test's bus, to wait for the drive's answer to a SYNC."""
    recorder = Wire(can.Bus(interface="virtual", channel=channel))
    yield recorder
    recorder.close()


@pytest.mark.parametrize("period_ms", [20, 10, 2.5, 50])
def test_open_writes_the_interpolation_time_period_from_cycle_period_ms(simulation, open_drive, other_master, period_ms):
    simulation.add(SimulatedCia402Drive(NODE))
    open_drive(node_id=NODE, mode_of_operation="cyclic_velocity", cycle_period_ms=period_ms)
    # Read back by python canopen's own SDO client: 0x60C2 is value x 10^index seconds.
    node = other_master.add_node(NODE, packaged_eds(DRIVE_EDS))
    value = struct.unpack("<B", node.sdo.upload(0x60C2, 1))[0]
    index = struct.unpack("<b", node.sdo.upload(0x60C2, 2))[0]
    assert value * 10.0**index == pytest.approx(period_ms / 1000.0)
    assert struct.unpack("<b", node.sdo.upload(0x6060, 0))[0] == 9


def test_cyclic_position_follows_a_ramp_of_targets_set_every_tick(simulation, network, open_drive):
    sim, drive, loop = cyclic_drive(simulation, network, open_drive)
    start = drive.actual_position
    step = 200  # counts per tick: 10000 counts/s, 146.5 rpm at 4096 counts a turn
    lags: list[int] = []
    speeds: list[float] = []
    targets: list[int] = []

    def decide() -> None:
        target = start + step * (len(targets) + 1)
        targets.append(target)
        drive.set_target_position(target)
        if len(targets) > 5:  # past the start; feedback is one tick old, the move one period long
            lags.append(targets[-1] - drive.actual_position)
            speeds.append(drive.actual_velocity)

    for _ in range(60):
        loop.tick(decide)
    drive.read()
    expected_rpm = step / TICK_S / COUNTS_PER_REVOLUTION * 60.0
    speed = sorted(speeds)[len(speeds) // 2]
    print(f"CSP ramp: lag {min(lags)}..{max(lags)} counts (a tick is {step}), velocity actual "
          f"median {speed:.1f} rpm for {expected_rpm:.1f}")
    # Two ticks behind: feedback one tick old, each target reached one period after its SYNC; a
    # tick run late and the next one early (a loaded machine) can add one more.
    assert all(0 <= lag <= 4 * step for lag in lags), lags
    assert speed == pytest.approx(expected_rpm, rel=0.05)
    assert drive.state is DriveState.ENABLED
    assert drive.diagnostics()["statusword"]["value"] & 0x1000  # bit 12: the drive follows the command
    # The targets stop moving: the drive settles on the last one.
    loop.run_until(lambda: drive.actual_position == targets[-1], 10, decide=lambda: drive.set_target_position(targets[-1]))


def test_cyclic_position_holds_where_the_drive_is_until_a_target_is_set(simulation, network, open_drive):
    sim, drive, loop = cyclic_drive(simulation, network, open_drive, sim_options={"initial_position": 12_345})
    for _ in range(10):
        loop.tick()
    drive.read()
    assert drive.actual_position == 12_345
    assert drive.state is DriveState.ENABLED and sim.fault_code is None


def test_cyclic_velocity_follows_a_target_per_tick_with_no_profile_ramp_of_its_own(simulation, network, open_drive):
    sim, drive, loop = cyclic_drive(simulation, network, open_drive, mode="cyclic_velocity")
    drive.set_velocity(3000.0)
    # Profile velocity takes 0.5 s at the 6000 rpm/s of 0x6083 for this step; in cyclic
    # synchronous velocity the host is the profile, and the drive follows within its own loop.
    ticks = loop.run_until(lambda: drive.actual_velocity >= 2900.0, 20)
    speeds = []
    for tick in range(20):  # a ramp down, one set-point per tick
        drive.set_velocity(3000.0 - 100.0 * tick)
        loop.tick()
        drive.read()
        speeds.append(drive.actual_velocity)
    print(f"CSV: 3000 rpm in {ticks} ticks; ramp down followed: {speeds[-1]:.0f} rpm for {3000 - 1900} rpm")
    assert ticks * TICK_S < 0.5
    # Behind the ramp (5000 rpm/s) by the drive's own lag (50 ms) and the tick of feedback delay.
    assert 1100.0 <= speeds[-1] <= 1100.0 + 5000.0 * (0.05 + 2 * TICK_S)
    position = drive.actual_position  # cyclic velocity maps position actual on the second TPDO
    loop.tick()
    drive.read()
    assert drive.actual_position > position


def test_cyclic_torque_is_sent_every_tick(simulation, network, open_drive):
    sim, drive, loop = cyclic_drive(simulation, network, open_drive, mode="cyclic_torque")
    drive.set_target_torque(150)
    loop.run_until(lambda: drive.actual_torque == 150, 20)
    assert sim.mode == 10 and drive.mode_display == 10


@pytest.mark.parametrize("limit", [3, 5])
def test_targets_that_stop_coming_fault_the_drive_with_emcy_0x8700(simulation, network, open_drive, wire, limit):
    sim, drive, loop = cyclic_drive(simulation, network, open_drive, sim_options={"missed_targets_limit": limit})
    step = 50
    for tick in range(10):
        drive.set_target_position(drive.actual_position + step)
        loop.tick()
    # The loop goes on sending SYNC but no RPDO (its write() is skipped): no target arrives.
    syncs = 0
    while True:
        drive.read()
        if drive.state is DriveState.FAULT:
            break
        mark = wire.mark()
        network.send_sync()
        syncs += 1
        assert syncs <= limit + 10, f"no FAULT after {syncs} SYNCs without a target"
        assert wire.wait_for(lambda m: m.arbitration_id == 0x180 + NODE, 2.0 * time_factor(), mark)
        time.sleep(TICK_S)  # the loop's own period
    fault = drive.fault
    print(f"missed_targets_limit {limit}: FAULT seen after {syncs} SYNCs without a target: {fault.text}")
    # The drive faults at the limit-th SYNC and says so in the TPDO that answers it, which the
    # next read() takes: the limit, plus at most one SYNC whose answer was still on its way.
    assert limit <= syncs <= limit + 2
    assert fault.code == SYNC_CONTROLLER and "0x8700" in fault.text
    assert sim.cia402_state is Cia402State.FAULT
    # The CommandedDrive rules: a fault needs reset_fault(); the host still wants the drive enabled.
    drive.reset_fault()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 30)
    held = drive.actual_position
    for _ in range(10):  # enabled again: the old target was dropped, the drive holds where it is
        loop.tick()
    drive.read()
    # (within what it coasted in the tick its position took to come back)
    assert abs(drive.actual_position - held) < step and drive.state is DriveState.ENABLED
    assert sim.fault_code is None


def test_a_loop_that_stops_sending_sync_faults_the_drive_after_its_sync_timeout(simulation, network, open_drive):
    period_s = 0.05
    sim, drive, loop = cyclic_drive(simulation, network, open_drive, mode="cyclic_velocity",
                                    sim_options={"sync_timeout_periods": 3}, cycle_period_ms=period_s * 1000)
    drive.set_velocity(500.0)
    for _ in range(5):
        loop.tick()
    last_sync = network.sync_sent_at(1)
    deadline = time.monotonic() + 5.0 * time_factor()
    while sim.fault_code is None:  # the loop stalls: no RPDO, no SYNC
        assert time.monotonic() < deadline, "the drive never noticed SYNC had stopped"
        time.sleep(0.005)  # polling what another thread sets, not synchronisation
    faulted_after = time.monotonic() - last_sync
    print(f"no SYNC: FAULT 0x{sim.fault_code:04X} {faulted_after * 1000:.0f} ms after the last SYNC "
          f"(3 periods of {period_s * 1000:.0f} ms)")
    assert sim.fault_code == SYNC_CONTROLLER
    assert faulted_after >= 3 * period_s  # never before its timeout
    loop.tick()
    drive.read()
    loop.tick()
    drive.read()
    assert drive.state is DriveState.FAULT and drive.fault.code == SYNC_CONTROLLER


def test_a_sync_period_other_than_cycle_period_ms_is_warned_of_once(simulation, network, open_drive, caplog):
    caplog.set_level(logging.WARNING, logger="ladder.drivers.canopen.drive")
    sim, drive, loop = cyclic_drive(simulation, network, open_drive, mode="cyclic_velocity")
    slow = TickLoop(network, [drive], tick_s=2 * TICK_S)  # the loop runs at half the rate it says
    for _ in range(40):
        slow.tick()
        drive.read()
    warnings = [r.getMessage() for r in caplog.records if "SYNC comes every" in r.getMessage()]
    print(warnings)
    assert len(warnings) == 1
    assert "cycle_period_ms" in warnings[0] and "is 20 ms" in warnings[0]
    assert drive.diagnostics()["sync_period_ms"] == pytest.approx(40.0, rel=0.25)


def test_a_matching_loop_is_not_warned_of(simulation, network, open_drive, wire, caplog):
    caplog.set_level(logging.WARNING, logger="ladder.drivers.canopen.drive")
    sim, drive, loop = cyclic_drive(simulation, network, open_drive, mode="cyclic_velocity")
    mark = wire.mark()
    for _ in range(40):
        loop.tick()
        drive.read()
    # What the bus carried, stamped by python-can as each SYNC went out: the truth the warning is held to.
    sent = [frame.timestamp for frame in wire.since(mark) if frame.arbitration_id == 0x080]
    intervals = sorted(later - earlier for earlier, later in zip(sent, sent[1:]))
    carried_s = intervals[len(intervals) // 2]
    warned = [r.getMessage() for r in caplog.records if "SYNC comes every" in r.getMessage()]
    print(f"SYNC every {carried_s * 1000:.1f} ms on the bus (median of {len(intervals)}); warnings: {warned}")
    if abs(carried_s - TICK_S) <= 0.1 * TICK_S:
        assert not warned  # the loop kept its 20 ms
    else:
        # A loaded machine slowed the test's loop itself (seen: 24.9 ms beside the whole suite):
        # then any warning must name the period the bus really carried.
        for message in warned:
            named_ms = float(message.split("SYNC comes every ")[1].split(" ms")[0])
            assert named_ms == pytest.approx(carried_s * 1000, rel=0.25), message


def test_a_lost_cyclic_drive_comes_back_disabled_and_holds_where_it_is(simulation, network, open_drive):
    sim, drive, loop = cyclic_drive(simulation, network, open_drive)
    for _ in range(10):
        drive.set_target_position(drive.actual_position + 100)
        loop.tick()
    sim.stop_heartbeat()
    loop.run_until(lambda: drive.state is DriveState.OFFLINE, 50)
    sim.resume_heartbeat()
    loop.run_until(lambda: drive.state is DriveState.DISABLED, 150)
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 25)
    held = drive.actual_position
    for _ in range(10):
        loop.tick()
    drive.read()
    assert abs(drive.actual_position - held) < 100  # not where the old targets led
    assert sim.fault_code is None


def test_a_cyclic_mode_needs_cycle_period_ms(network):
    with pytest.raises(ConfigError, match=r"cart.toml \[left\]: cycle_period_ms: is needed in mode_of_operation 'cyclic_position'"):
        settings_from_mapping(Cia402DriveSettings, {"node_id": 3, "mode_of_operation": "cyclic_position"},
                              "cart.toml [left]")
    with pytest.raises(DriverError, match=r"node 3.*cycle_period_ms is needed"):
        Cia402Drive(network, Cia402DriveSettings(node_id=3, mode_of_operation=8))
    with pytest.raises(ConfigError, match=r"cycle_period_ms: a period of 300000 ms cannot be written to 0x60C2"):
        settings_from_mapping(Cia402DriveSettings, {"node_id": 3, "mode_of_operation": 9, "cycle_period_ms": 300_000},
                              "cart.toml [left]")
