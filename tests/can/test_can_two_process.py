"""Two processes on one CAN bus: on udp_multicast in a private namespace, and on SocketCAN vcan0.

Each test runs once per backend (see the ``shared_bus`` fixture); inside the VM stage only the
vcan ones run. Deadlines are generous and scaled by ``LADDER_TEST_TIME_FACTOR``: nothing here
judges timing.
"""

from __future__ import annotations

import queue
import subprocess
import time
from pathlib import Path

import can
import canopen
import pytest

from tests.support import time_factor

HERE = Path(__file__).parent
FRAME_ECHO_PEER = HERE / "frame_echo_peer.py"
SLAVE_PEER = HERE / "canopen_slave_peer.py"
NODE_ID = 5

BOOT_UP, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0, 4, 5, 127


def receive_frame(bus: can.BusABC, arbitration_id: int, timeout: float) -> can.Message:
    deadline = time.monotonic() + timeout * time_factor()
    while (remaining := deadline - time.monotonic()) > 0:
        message = bus.recv(remaining)
        if message is not None and message.arbitration_id == arbitration_id:
            return message
    raise AssertionError(f"no frame with id 0x{arbitration_id:x} within {timeout} s")


def next_matching(items: queue.Queue, wanted: object, timeout: float, what: str) -> list:
    """Take items until one equals ``wanted``; return all taken. Fails after ``timeout`` s."""
    deadline = time.monotonic() + timeout * time_factor()
    seen = []
    while (remaining := deadline - time.monotonic()) > 0:
        try:
            item = items.get(timeout=remaining)
        except queue.Empty:
            break
        seen.append(item)
        if item == wanted:
            return seen
    raise AssertionError(f"{what}: wanted {wanted!r}, saw {seen!r}")


def test_frame_sent_by_one_process_arrives_in_another(shared_bus) -> None:
    peer = shared_bus.start_python(FRAME_ECHO_PEER, stdin=subprocess.PIPE, timeout=30)
    bus = shared_bus.open_here()
    try:
        bus.send(can.Message(arbitration_id=0x123, data=b"\x01\x02\xfe", is_extended_id=False))
        assert peer.wait_for_line("received 123 0102fe", timeout=10)
        answer = receive_frame(bus, 0x124, timeout=10)
        assert bytes(answer.data) == b"\x01\x02\xfe"
    finally:
        bus.shutdown()


def test_canopen_master_and_local_node_slave_exchange_nmt_sdo_and_sync_pdos(
    shared_bus, slave_peer_module
) -> None:
    shared_bus.start_python(SLAVE_PEER, str(NODE_ID), stdin=subprocess.PIPE, timeout=60)
    network = canopen.Network(shared_bus.open_here())
    network.connect()
    try:
        node = network.add_node(NODE_ID, slave_peer_module.build_object_dictionary())
        # canopen tries an SDO once, 0.3 s by default: in the emulated VM the first answer from a
        # freshly booted peer took ~0.5 s, so the wait scales like every other one here.
        node.sdo.RESPONSE_TIMEOUT = node.sdo.RESPONSE_TIMEOUT * time_factor()
        states: queue.Queue[int] = queue.Queue()
        node.nmt.add_heartbeat_callback(states.put)

        # NMT: reset -> boot-up -> heartbeat in PRE-OPERATIONAL
        node.nmt.state = "RESET COMMUNICATION"
        next_matching(states, BOOT_UP, 10, "boot-up after NMT reset")
        node.sdo[0x1017].raw = 50
        next_matching(states, PRE_OPERATIONAL, 10, "heartbeat after boot-up")

        # SDO expedited (4 bytes or fewer) and segmented (more)
        assert node.sdo[0x1000].raw == 0x00020192
        node.sdo[0x2000].raw = 0xDEADBEEF
        assert node.sdo[0x2000].raw == 0xDEADBEEF
        assert node.sdo[0x1008].raw == slave_peer_module.DEVICE_NAME
        blob = bytes(range(256)) * 2
        node.sdo[0x2001].raw = blob
        assert node.sdo[0x2001].raw == blob
        with pytest.raises(canopen.SdoAbortedError) as aborted:
            node.sdo.upload(0x2100, 0)
        assert aborted.value.code == 0x06020000

        # PDO mapping written by the master over SDO; the slave applies it itself
        node.tpdo.read()
        node.rpdo.read()
        transmit = node.tpdo[1]
        transmit.clear()
        transmit.add_variable(slave_peer_module.SYNC_COUNTER)
        transmit.add_variable(slave_peer_module.RPDO_TARGET)
        transmit.trans_type = 1
        transmit.enabled = True
        transmit.save()
        receive = node.rpdo[1]
        receive.clear()
        receive.add_variable(slave_peer_module.RPDO_TARGET)
        receive.trans_type = 255
        receive.enabled = True
        receive.save()
        replies: queue.Queue[tuple[int, int]] = queue.Queue()
        transmit.add_callback(
            lambda pdo: replies.put((pdo["SYNC counter"].raw, pdo["RPDO target"].raw))
        )

        node.nmt.state = "OPERATIONAL"
        next_matching(states, OPERATIONAL, 10, "heartbeat after NMT start")

        # SYNC-driven TPDOs: one reply per SYNC, the counter moving on by one each time
        counters = []
        for _ in range(5):
            network.sync.transmit()
            counters.append(replies.get(timeout=10 * time_factor())[0])
        assert counters == list(range(counters[0], counters[0] + 5))

        # RPDO: the slave copies its data into its dictionary; the next TPDO carries it back
        receive["RPDO target"].raw = 4242
        receive.transmit()
        for _ in range(10):
            network.sync.transmit()
            if replies.get(timeout=10 * time_factor())[1] == 4242:
                break
        else:
            raise AssertionError("the RPDO value never came back in a TPDO")
        assert node.sdo[slave_peer_module.RPDO_TARGET].raw == 4242

        node.nmt.state = "STOPPED"
        next_matching(states, STOPPED, 10, "heartbeat after NMT stop")
    finally:
        network.disconnect()
