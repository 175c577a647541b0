"""A CiA 402 drive that leaves OPERATIONAL, or whose TPDO stops, is lost (issue 10, point 1).

The rules come from CiA 301, written out here: the NMT state byte a heartbeat carries, and the
NMT commands another master may send. The drive under test is our simulated drive; the one
who stops it is python canopen's own master, or a plain python-can bus sending raw frames.
"""

from __future__ import annotations

import re
import struct
import time

import can
import pytest

from drivers.base import DriveState, WantedState
from drivers.canopen.cia402 import Cia402State
from drivers.canbus import CanBusSettings
from drivers.canopen.drive import Cia402Drive
from drivers.canopen.network import CanOpenNetwork
from drivers.canopen.settings import CanOpenNetworkSettings, Cia402DriveSettings, packaged_eds
from drivers.canopen.sim import SimulatedCia402Drive

from .conftest import TICK_S, TickLoop, received_frames

NODE = 5

# CiA 301, heartbeat message: the NMT state of the producer in the one data byte.
HEARTBEAT_STATE_BYTE = {"BOOT-UP": 0x00, "STOPPED": 0x04, "OPERATIONAL": 0x05, "PRE-OPERATIONAL": 0x7F}
# A node its master has started is OPERATIONAL; these states mean it is no longer.
NOT_OPERATIONAL = ("STOPPED", "PRE-OPERATIONAL")
# CiA 301 NMT node control: command specifier in byte 0, node id in byte 1.
NMT_COMMAND = {"START": 0x01, "STOP": 0x02, "ENTER PRE-OPERATIONAL": 0x80, "RESET COMMUNICATION": 0x82}
NMT_COMMAND_LEADS_TO = {"STOP": "STOPPED", "ENTER PRE-OPERATIONAL": "PRE-OPERATIONAL"}
# CiA 301 PDO communication parameter, sub-index 1 (COB-ID): bit 31 set means "PDO not valid".
PDO_NOT_VALID = 0x8000_0000


# Tests of the TPDO watch run their loop at 10 Hz: its 3 SYNCs are then 300 ms, the margin the
# heartbeat timeout has in these tests (the simulated drive shares this process and its GIL).
SLOW_TICK_S = 0.1


def enabled_drive_at(simulation, network, open_drive, rpm, tick_s=TICK_S, **settings):
    sim = simulation.add(SimulatedCia402Drive(NODE))
    drive = open_drive(node_id=NODE, **settings)
    loop = TickLoop(network, [drive], tick_s)
    drive.enable()
    drive.set_velocity(rpm)
    loop.run_until(lambda: abs(drive.actual_velocity - rpm) <= 5.0, 100)
    return sim, drive, loop


def check_back_disabled_then_enabled(sim, drive, loop):
    """The rule after any loss: back DISABLED, stays so until enable(), then drives again."""
    loop.run_until(lambda: drive.diagnostics()["recovered"] == 1, 150)
    loop.run_until(lambda: drive.state is DriveState.DISABLED, 20)
    assert sim.nmt_state == "OPERATIONAL"  # it was reset, configured and started again
    for _ in range(5):
        loop.tick()
    drive.read()
    assert drive.state is DriveState.DISABLED
    # CiA 402: the power stage is off in both (DISABLED is "shutdown", READY TO SWITCH ON).
    assert sim.cia402_state in (Cia402State.SWITCH_ON_DISABLED, Cia402State.READY_TO_SWITCH_ON)
    assert sim.target_velocity == 0
    drive.enable()
    drive.set_velocity(300.0)
    loop.run_until(lambda: abs(drive.actual_velocity - 300.0) <= 5.0, 100)


def check_held_until_reset(sim, drive, loop, raw_bus, state):
    """A drive stopped from elsewhere stays so (no NMT from this controller: no reset, no START,
    for a second) until the cart's reset_fault()."""
    received_frames(raw_bus)  # what came before
    for _ in range(round(1.0 / TICK_S)):
        loop.tick()
    assert [bytes(f.data) for f in received_frames(raw_bus) if f.arbitration_id == 0x000] == []
    assert sim.nmt_state == state and drive.state is DriveState.OFFLINE
    assert drive.diagnostics()["recovered"] == 0
    drive.reset_fault()
    check_back_disabled_then_enabled(sim, drive, loop)


@pytest.mark.timeout(30)
@pytest.mark.parametrize("command", ["STOP", "ENTER PRE-OPERATIONAL"])
def test_a_drive_someone_else_takes_out_of_operational_is_lost_and_held_until_the_carts_reset(
    simulation, network, open_drive, other_master, raw_bus, command
):
    # The TPDO watch is widened so that this test sees the heartbeat rule alone.
    sim, drive, loop = enabled_drive_at(
        simulation, network, open_drive, 800.0, heartbeat_period_ms=50, heartbeat_timeout_ms=300,
        tpdo_timeout_syncs=20,
    )
    someone_else = other_master.add_node(NODE, packaged_eds("cia402_velocity_drive.eds"))
    someone_else.nmt.send_command(NMT_COMMAND[command])
    samples = []

    def lost() -> bool:
        samples.append((drive.state, drive.actual_velocity, drive.diagnostics()["offline_reason"]))
        return drive.diagnostics()["lost"] == 1

    # The state shows in the drive's next heartbeat (every 50 ms): lost within 15 ticks.
    loop.run_until(lost, 15)
    state = NMT_COMMAND_LEADS_TO[command]
    reason = f"NMT state {state} (heartbeat 0x{HEARTBEAT_STATE_BYTE[state]:02X}): held until reset"
    assert samples[-1] == (DriveState.OFFLINE, 0.0, reason)  # no stale velocity once lost
    assert drive.diagnostics()["last_loss_reason"] == reason
    assert drive.velocity_command == 0.0
    assert drive.wanted_state is WantedState.DISABLED
    check_held_until_reset(sim, drive, loop, raw_bus, state)


@pytest.mark.timeout(30)
def test_as_the_sole_nmt_master_the_driver_restarts_a_drive_stopped_from_elsewhere(simulation, channel, other_master):
    network = CanOpenNetwork(CanOpenNetworkSettings(bus=CanBusSettings(interface="virtual", channel=channel),
                                                    sole_nmt_master=True))
    network.open()
    drive = None
    try:
        sim = simulation.add(SimulatedCia402Drive(NODE))
        drive = Cia402Drive(network, Cia402DriveSettings(node_id=NODE, heartbeat_period_ms=50,
                                                         heartbeat_timeout_ms=300, tpdo_timeout_syncs=20))
        drive.open()
        loop = TickLoop(network, [drive], TICK_S)
        drive.enable()
        drive.set_velocity(800.0)
        loop.run_until(lambda: abs(drive.actual_velocity - 800.0) <= 5.0, 100)
        other_master.add_node(NODE, packaged_eds("cia402_velocity_drive.eds")).nmt.send_command(NMT_COMMAND["STOP"])
        loop.run_until(lambda: drive.diagnostics()["lost"] == 1, 15)
        assert drive.diagnostics()["last_loss_reason"] == "NMT state STOPPED (heartbeat 0x04)"
        check_back_disabled_then_enabled(sim, drive, loop)  # with no reset_fault()
    finally:
        if drive is not None:
            drive.close()
        network.close()


@pytest.mark.timeout(30)
@pytest.mark.parametrize("state", NOT_OPERATIONAL + ("BOOT-UP",))
def test_one_heartbeat_that_is_not_operational_is_enough(
    simulation, network, open_drive, raw_bus, state
):
    sim, drive, loop = enabled_drive_at(simulation, network, open_drive, 500.0)
    for _ in range(5):  # an OPERATIONAL heartbeat from elsewhere is no news
        raw_bus.send(can.Message(arbitration_id=0x700 + NODE, data=[0x05], is_extended_id=False))
        loop.tick()
    assert drive.diagnostics()["lost"] == 0 and drive.state is DriveState.ENABLED
    # One heartbeat in another state, while the drive's own keep saying OPERATIONAL.
    raw_bus.send(
        can.Message(arbitration_id=0x700 + NODE, data=[HEARTBEAT_STATE_BYTE[state]], is_extended_id=False)
    )
    loop.run_until(lambda: drive.diagnostics()["lost"] == 1, 5)
    expected = (
        "it sent a boot-up (it restarted)" if state == "BOOT-UP"
        else f"NMT state {state} (heartbeat 0x{HEARTBEAT_STATE_BYTE[state]:02X}): held until reset"
    )
    assert drive.diagnostics()["last_loss_reason"] == expected
    assert drive.wanted_state is WantedState.DISABLED
    if state != "BOOT-UP":  # a restart is recovered as before; a change of state waits for the cart
        drive.reset_fault()
    check_back_disabled_then_enabled(sim, drive, loop)


@pytest.mark.timeout(30)
def test_a_drive_whose_tpdo_stops_is_lost_within_the_window_and_stale_feedback_is_never_shown(
    simulation, network, open_drive, other_master, raw_bus
):
    syncs = 3  # the default of tpdo_timeout_syncs
    assert Cia402DriveSettings(node_id=NODE).tpdo_timeout_syncs == syncs
    sim, drive, loop = enabled_drive_at(
        simulation, network, open_drive, 800.0, SLOW_TICK_S, tpdo_timeout_syncs=syncs
    )
    tpdo = 0x180 + NODE
    # Someone else makes the drive's TPDO 1 invalid over SDO; its heartbeat goes on.
    someone_else = other_master.add_node(NODE, packaged_eds("cia402_velocity_drive.eds"))
    received_frames(raw_bus)
    someone_else.sdo.download(0x1800, 1, struct.pack("<I", tpdo | PDO_NOT_VALID))
    syncs_before = network.syncs_sent
    unanswered = 0  # SYNCs on the bus since the drive's last TPDO, as a bystander sees them
    samples = []

    def lost() -> bool:
        nonlocal unanswered
        for frame in received_frames(raw_bus):
            if frame.arbitration_id == 0x080:
                unanswered += 1
            elif frame.arbitration_id == tpdo:
                unanswered = 0
        samples.append((drive.state, drive.actual_velocity, unanswered))
        return drive.state is DriveState.OFFLINE

    loop.run_until(lost, 3 * syncs)
    assert network.syncs_sent - syncs_before <= syncs + 2
    diagnostics = drive.diagnostics()
    assert re.fullmatch(r"no TPDO for \d+ ms \(the last 3 SYNCs got no answer\)", diagnostics["offline_reason"])
    # It was the TPDO rule: the heartbeat was fresh and said OPERATIONAL.
    assert diagnostics["nmt_state"] == {"value": 0x05, "text": "OPERATIONAL"} and diagnostics["heartbeat_age_s"] < 0.3
    # Until the loss, what was shown came from a TPDO at most `syncs` SYNCs old; then nothing.
    for state, rpm, unanswered_then in samples[:-1]:
        assert state is DriveState.ENABLED and unanswered_then <= syncs, samples
    assert samples[-1][:2] == (DriveState.OFFLINE, 0.0)
    assert drive.cia402_state is None
    assert drive.velocity_command == 0.0
    check_back_disabled_then_enabled(sim, drive, loop)  # recovery maps the TPDO again


@pytest.mark.timeout(30)
def test_a_host_that_stops_sending_sync_does_not_lose_its_drive(simulation, network, open_drive):
    syncs = 3
    sim, drive, loop = enabled_drive_at(
        simulation, network, open_drive, 500.0, SLOW_TICK_S, tpdo_timeout_syncs=syncs
    )
    # The loop goes on reading and writing but sends no SYNC (a host pausing its own bus
    # cycle): no TPDO is due, so none missing is a loss. Heartbeats show the drive is there.
    next_due = time.monotonic()
    for _ in range(3 * syncs):
        drive.read()
        drive.write()
        assert drive.state is DriveState.ENABLED
        next_due += SLOW_TICK_S
        time.sleep(max(0.0, next_due - time.monotonic()))  # the loop's own period
    assert drive.diagnostics()["feedback_age_s"] > 2 * syncs * SLOW_TICK_S
    loop.run_until(lambda: drive.diagnostics()["feedback_age_s"] < SLOW_TICK_S * 2, 5)
    assert drive.diagnostics()["lost"] == 0
    assert drive.state is DriveState.ENABLED
    loop.run_until(lambda: abs(drive.actual_velocity - 500.0) <= 5.0, 20)


@pytest.mark.timeout(30)
def test_the_first_tpdo_after_a_start_has_the_whole_window(simulation, network, open_drive):
    simulation.add(SimulatedCia402Drive(NODE))
    drive = open_drive(node_id=NODE, tpdo_timeout_syncs=2)
    loop = TickLoop(network, [drive], SLOW_TICK_S)
    for _ in range(10):  # SYNCs every tick from the first: each answered within the window
        loop.tick()
    drive.read()
    assert drive.state is DriveState.DISABLED and drive.diagnostics()["lost"] == 0


@pytest.mark.timeout(30)
def test_sync_sent_back_to_back_after_a_stall_is_no_period_of_silence(network):
    """The rule counts SYNC periods: SYNCs a host sends in a burst (its ticks catching up after a
    stall) are owed answers, but a node that has not answered them yet within a few ms is not
    silent for ``syncs`` periods. Once that much time has passed too, it is."""
    period_s, syncs = 0.02, 3
    next_due = time.monotonic()
    for _ in range(12):  # a steady bus cycle: the network measures its SYNC period
        network.send_sync()
        next_due += period_s
        time.sleep(max(0.0, next_due - time.monotonic()))  # pacing the cycle, not waiting on anything
    assert network.sync_period == pytest.approx(period_s, abs=0.01)
    answered_at = time.monotonic()  # the node answered the 12th SYNC
    for _ in range(2 * syncs):  # a stall, then the missed ticks run back to back
        network.send_sync()
    burst_ended = time.monotonic()
    # Every SYNC of the burst is half a period old: by the count alone, 6 went unanswered.
    soon = burst_ended + period_s
    assert network.pdo_silence(answered_at, 0.0, syncs, soon) is None
    # After `syncs` periods with no answer (and those SYNCs sent), the node is silent.
    later = answered_at + syncs * period_s + 0.001
    reason = network.pdo_silence(answered_at, 0.0, syncs, max(later, soon))
    assert reason is not None and re.fullmatch(r"no TPDO for \d+ ms \(the last 3 SYNCs got no answer\)", reason)
