"""Safe Torque Off on a CiA 402 drive, held to how Maxon EPOS4 drives report it (EPOS4 firmware
specification, error code list: 0x8A88 "STO error"; CiA 402 statusword bits 0-3, 5, 6):

=======================================  ===============================================
what happens                             what the drive does
=======================================  ===============================================
STO opens with the power stage on        power stage off, FAULT, EMCY 0x8A88, error register
                                         bit 0 (generic error)
STO opens with the power stage off       nothing yet: the drive stays where it is
switch on asked with STO open            refused: FAULT, EMCY 0x8A88
fault reset with STO still open          does not take: FAULT stays
fault reset once STO is closed           SWITCH ON DISABLED, and the drive may be enabled
=======================================  ===============================================

The drive side is read by python canopen's own master; the driver side checks that
``Cia402Drive`` names it ``STO active: drive cannot enable``, never a timeout."""

from __future__ import annotations


import canopen
import pytest

from drivers.base import DriveState
from drivers.canopen.settings import DRIVE_EDS, packaged_eds
from drivers.canopen.sim import SimulatedCia402Drive
from tests.support import time_factor

from .conftest import TickLoop

FACTOR = time_factor()
NODE = 5
EPOS4_STO_ERROR = 0x8A88  # written out from the maker's table, not taken from the simulator
GENERIC_ERROR_BIT = 0x01
STATUS_STATE_MASK = 0x006F  # CiA 402: bits 0-3, 5 and 6 tell the state
FAULT_STATUS = 0x0008  # fault: xxxx xxxx x0xx 1000 (bit 5 is don't care in FAULT)
FAULT_MASK = 0x004F
SWITCH_ON_DISABLED_STATUS = 0x0040
OPERATION_ENABLED_STATUS = 0x0027



def _remote(master: canopen.Network) -> canopen.RemoteNode:
    node = master.add_node(NODE, packaged_eds(DRIVE_EDS))
    node.sdo.RESPONSE_TIMEOUT = 0.3 * FACTOR
    return node


def _enable(node: canopen.RemoteNode) -> None:
    node.sdo[0x6060].raw = 3  # profile velocity
    for controlword in (0x06, 0x07, 0x0F):  # shutdown, switch on, enable operation
        node.sdo[0x6040].raw = controlword


@pytest.mark.timeout(60)
def test_sto_opening_under_power_faults_the_drive_with_the_epos4_code(simulation, master):
    drive = simulation.add(SimulatedCia402Drive(NODE))
    node = _remote(master)
    _enable(node)
    assert node.sdo[0x6041].raw & STATUS_STATE_MASK == OPERATION_ENABLED_STATUS

    node.emcy.reset()
    drive.open_sto()
    error = node.emcy.wait(EPOS4_STO_ERROR, timeout=2 * FACTOR)
    assert error is not None and error.register & GENERIC_ERROR_BIT
    assert node.sdo[0x6041].raw & FAULT_MASK == FAULT_STATUS
    assert node.sdo[0x603F].raw == EPOS4_STO_ERROR  # CiA 402's error code object says the same

    node.sdo[0x6040].raw = 0x80  # fault reset, with the input still open
    assert node.sdo[0x6041].raw & FAULT_MASK == FAULT_STATUS

    drive.close_sto()
    node.sdo[0x6040].raw = 0x00
    node.sdo[0x6040].raw = 0x80  # a rising edge of bit 7
    assert node.sdo[0x6041].raw & FAULT_MASK == SWITCH_ON_DISABLED_STATUS
    _enable(node)
    assert node.sdo[0x6041].raw & STATUS_STATE_MASK == OPERATION_ENABLED_STATUS


@pytest.mark.timeout(60)
def test_sto_open_with_the_power_stage_off_refuses_the_switch_on(simulation, master):
    drive = simulation.add(SimulatedCia402Drive(NODE))
    node = _remote(master)
    node.emcy.reset()
    drive.open_sto()
    node.sdo[0x6040].raw = 0x06  # shutdown: READY TO SWITCH ON, power stage still off
    assert node.sdo[0x6041].raw & STATUS_STATE_MASK == 0x0021
    assert not node.emcy.active  # nothing to report yet

    node.sdo[0x6040].raw = 0x07  # switch on: the power stage would come on
    # The EMCY goes out while the write is handled, before the SDO answer: the master has it now.
    assert [error.code for error in node.emcy.active] == [EPOS4_STO_ERROR]
    assert node.sdo[0x6041].raw & FAULT_MASK == FAULT_STATUS


@pytest.mark.timeout(60)
def test_the_driver_names_sto_and_gets_the_drive_back_only_after_the_release(simulation, network, open_drive):
    sim = simulation.add(SimulatedCia402Drive(NODE))
    drive = open_drive(node_id=NODE)
    loop = TickLoop(network, [drive])
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 50)

    sim.open_sto()
    loop.run_until(lambda: drive.state is DriveState.FAULT, 50)
    assert drive.fault is not None and drive.fault.code == EPOS4_STO_ERROR
    assert "STO active: drive cannot enable" in drive.fault.text
    assert drive.fault.detail["sto"] is True

    drive.reset_fault()  # the input is still open: the drive stays in FAULT, named as STO
    drive.enable()
    for _ in range(30):
        loop.tick()
    drive.read()
    assert drive.state is DriveState.FAULT
    assert "STO active" in drive.fault.text and "could not" not in drive.fault.text

    sim.close_sto()
    drive.reset_fault()
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 100)
    assert drive.fault is None
