"""python canopen's own CiA 402 master (``BaseNode402``) against the simulated drive.

An independent master: it reads the drive's PDO configuration by SDO, follows the statusword
from the drive's TPDO, sends the controlword on the drive's RPDO and walks the state machine by
its own transition table. The simulated drive must work with it as a real drive would.
"""

from __future__ import annotations

import logging
import time

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from drivers.canopen.settings import DRIVE_EDS, packaged_eds
from drivers.canopen.sim import SimulatedCia402Drive
from tests.support import time_factor

NODE = 3
FACTOR = time_factor()
SYNC_PERIOD_S = 0.02  # BaseNode402 waits 0.2 s at most for a TPDO: SYNC must come faster than that
# BaseNode402's own timeouts (0.2-0.8 s) are for a drive on a quiet bus; on a loaded 2-core test
# machine the drive shares the process with the master, so they are given more room.
LOAD_MARGIN = 5 * FACTOR



def wait_until(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)  # polling a value another thread updates, not synchronisation


@pytest.mark.timeout(60)
def test_base_node_402_enables_the_simulated_drive_and_it_follows_the_target_velocity(simulation, master, caplog):
    caplog.set_level(logging.WARNING)
    sim = simulation.add(SimulatedCia402Drive(NODE))
    node = BaseNode402(NODE, packaged_eds(DRIVE_EDS))
    for name in ("TIMEOUT_SWITCH_STATE_FINAL", "TIMEOUT_SWITCH_STATE_SINGLE", "TIMEOUT_CHECK_TPDO",
                 "TIMEOUT_SWITCH_OP_MODE"):
        setattr(node, name, getattr(BaseNode402, name) * LOAD_MARGIN)
    master.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 0.3 * LOAD_MARGIN

    node.sdo[0x1017].raw = 100  # heartbeat, so the master sees the node's NMT state
    assert node.nmt.wait_for_heartbeat(2 * FACTOR) == "PRE-OPERATIONAL"
    node.setup_402_state_machine()  # reads every PDO's configuration by SDO
    assert 0x6041 in node.tpdo_values and 0x6040 in node.rpdo_pointers

    node.nmt.state = "OPERATIONAL"
    master.sync.start(SYNC_PERIOD_S)
    node.state = "OPERATION ENABLED"  # 2, 3, 4 by its own table, each confirmed by a TPDO
    assert node.state == "OPERATION ENABLED"
    assert sim.cia402_state.name == "OPERATION_ENABLED"

    node.op_mode = "PROFILED VELOCITY"  # 0x6060 by SDO (not in a PDO), confirmed through 0x6061
    assert node.op_mode == "PROFILED VELOCITY"

    target = node.rpdo_pointers[0x60FF]
    target.raw = 750
    target.pdo_parent.transmit()  # RPDO1 carries controlword and target velocity
    wait_until(lambda: abs(node.tpdo_values[0x606C] - 750) <= 5, 3 * FACTOR, "0x606C 750 in the TPDO")
    velocity_by_sdo = node.sdo[0x606C].raw
    assert abs(velocity_by_sdo - 750) <= 5
    print(f"BaseNode402: OPERATION ENABLED, PROFILED VELOCITY, 0x606C {node.tpdo_values[0x606C]} "
          f"by TPDO and {velocity_by_sdo} by SDO for a target of 750")

    node.state = "SWITCH ON DISABLED"  # transition 9, then the power stage is off
    assert sim.cia402_state.name == "SWITCH_ON_DISABLED"
    wait_until(lambda: abs(node.tpdo_values[0x606C]) <= 5, 3 * FACTOR, "0x606C back to 0")
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
