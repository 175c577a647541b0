"""The simulated nodes' own fault injection, seen by python canopen's master (an independent
CiA 301 implementation): a node leaving OPERATIONAL by itself says so in its heartbeat and serves
what CiA 301 says its new state serves; an EMCY warning leaves the drive as it was; the BMS's
state of charge jump and voltage sag reach the master's SDO reads."""

from __future__ import annotations

import time

import canopen
import pytest

from drivers.canopen.cia402 import Cia402State
from drivers.canopen.settings import BMS_EDS, DRIVE_EDS, packaged_eds
from drivers.canopen.sim import SimulatedBms, SimulatedCia402Drive
from tests.support import time_factor

FACTOR = time_factor()
DRIVE_NODE = 4
BMS_NODE = 12



def heartbeat_state(node: canopen.RemoteNode, wanted: str, timeout_s: float) -> str:
    """The NMT state the node's heartbeats carry, once it is ``wanted`` (or when time is up)."""
    deadline = time.monotonic() + timeout_s
    state = node.nmt.wait_for_heartbeat(timeout_s)
    while state != wanted and time.monotonic() < deadline:
        state = node.nmt.wait_for_heartbeat(max(0.01, deadline - time.monotonic()))
    return state


@pytest.mark.timeout(60)
@pytest.mark.parametrize("state", ["PRE-OPERATIONAL", "STOPPED"])
def test_a_node_leaving_operational_by_itself_says_so_in_its_heartbeat(simulation, master, state):
    simulation.add(SimulatedCia402Drive(DRIVE_NODE))
    node = master.add_node(DRIVE_NODE, packaged_eds(DRIVE_EDS))
    node.sdo.RESPONSE_TIMEOUT = 0.3 * FACTOR
    node.sdo[0x1017].raw = 50
    node.nmt.state = "OPERATIONAL"
    assert heartbeat_state(node, "OPERATIONAL", 2 * FACTOR) == "OPERATIONAL"

    simulation.nodes[0].leave_operational(state)
    assert heartbeat_state(node, state, 2 * FACTOR) == state
    # CiA 301: SDO is served in PRE-OPERATIONAL, not in STOPPED.
    if state == "PRE-OPERATIONAL":
        assert node.sdo[0x1017].raw == 50
    else:
        with pytest.raises(canopen.SdoCommunicationError):
            node.sdo[0x1017].raw


def test_leave_operational_refuses_a_state_it_cannot_drop_to(simulation):
    drive = simulation.add(SimulatedCia402Drive(DRIVE_NODE))
    with pytest.raises(ValueError, match="PRE-OPERATIONAL, STOPPED"):
        drive.leave_operational("OPERATIONAL")


@pytest.mark.timeout(60)
def test_an_emcy_warning_reaches_the_master_and_leaves_the_drive_as_it_was(simulation, master):
    drive = simulation.add(SimulatedCia402Drive(DRIVE_NODE))
    node = master.add_node(DRIVE_NODE, packaged_eds(DRIVE_EDS))
    before = drive.cia402_state
    drive.send_emergency(0x4210, 0x09)  # excess temperature, device: a warning
    error = node.emcy.wait(timeout=2 * FACTOR)
    assert error is not None and (error.code, error.register) == (0x4210, 0x09)
    assert drive.cia402_state is before is Cia402State.SWITCH_ON_DISABLED


@pytest.mark.timeout(60)
def test_the_bms_state_of_charge_jump_and_voltage_sag_reach_the_master(simulation, master):
    bms = simulation.add(SimulatedBms(BMS_NODE, state_of_charge=80.0))
    node = master.add_node(BMS_NODE, packaged_eds(BMS_EDS))
    node.sdo.RESPONSE_TIMEOUT = 0.3 * FACTOR
    bms.set_state_of_charge(15.0)
    assert node.sdo[0x2000].raw / 10 == pytest.approx(15.0, abs=0.1)
    volts_before = node.sdo[0x2001].raw / 100
    bms.voltage_sag_v = 6.0
    assert node.sdo[0x2001].raw / 100 == pytest.approx(volts_before - 6.0, abs=0.05)
    with pytest.raises(ValueError, match="0..100"):
        bms.set_state_of_charge(120.0)


def _enable_at(node: canopen.RemoteNode, rpm: int) -> None:
    """Profile velocity, OPERATION ENABLED through CiA 402's shutdown / switch on / enable
    operation controlwords (0x06, 0x07, 0x0F), target velocity ``rpm``; all by SDO."""
    node.sdo[0x6060].raw = 3
    for controlword in (0x06, 0x07, 0x0F):
        node.sdo[0x6040].raw = controlword
    node.sdo[0x60FF].raw = rpm
    assert node.sdo[0x6041].raw & 0x006F == 0x0027  # CiA 402: operation enabled


@pytest.mark.timeout(60)
@pytest.mark.parametrize("stop", SimulatedCia402Drive.POWER_LOSS_STOPS)
def test_a_drive_whose_power_goes_is_not_enabled_and_its_motor_not_driven(simulation, master, stop):
    """The silence fault is the drive's power going: nothing answers, nothing drives the motor
    (it runs down as with the power stage off, or its brake holds), and its target is lost; with
    the power back it boots afresh into SWITCH ON DISABLED (CiA 402: after its initialisation)."""
    drive = simulation.add(SimulatedCia402Drive(DRIVE_NODE, power_loss_stop=stop))
    node = master.add_node(DRIVE_NODE, packaged_eds(DRIVE_EDS))
    node.sdo.RESPONSE_TIMEOUT = 0.3 * FACTOR
    _enable_at(node, 600)
    deadline = time.monotonic() + 5 * FACTOR
    while drive.velocity < 590 and time.monotonic() < deadline:
        node.sdo[0x606C].raw  # the drive's velocity actual, as a master reads it
        drive.advance(time.monotonic())
    assert drive.velocity >= 590

    drive.go_silent()
    assert not drive.powered
    assert drive.cia402_state is not Cia402State.OPERATION_ENABLED
    assert (drive.target_velocity, drive.controlword) == (0, 0)
    if stop == "brake":
        assert drive.velocity == 0.0
    else:
        assert 0 < drive.velocity <= 600  # free-wheeling, not stopped dead
    with pytest.raises(canopen.SdoCommunicationError):
        node.sdo[0x6041].raw
    drive.advance(time.monotonic())
    deadline = time.monotonic() + 5 * FACTOR
    while drive.velocity > 0.5 and time.monotonic() < deadline:  # 0.5 rpm: at a standstill
        drive.advance(time.monotonic())
    assert drive.velocity <= 0.5
    assert drive.cia402_state is not Cia402State.OPERATION_ENABLED  # nothing the master sent counted

    drive.resume(reboot=True)
    assert drive.powered
    node.sdo[0x1017].raw  # it answers again
    assert node.sdo[0x6041].raw & 0x004F == 0x0040  # CiA 402: switch on disabled
    assert node.sdo[0x60FF].raw == 0


def test_a_drive_refuses_a_power_loss_stop_it_does_not_know():
    with pytest.raises(ValueError, match="power_loss_stop must be one of coast, brake, got 'spin'"):
        SimulatedCia402Drive(DRIVE_NODE, power_loss_stop="spin")
