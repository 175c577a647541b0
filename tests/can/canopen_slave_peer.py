"""A LocalNode-based CANopen slave that runs in a process of its own, for two-process tests.

Run: ``python canopen_slave_peer.py '<CanBusSettings as JSON>' [NODE_ID]``; prints ``ready`` once
it listens. canopen's LocalNode answers SDO and NMT but does no PDO work, so this peer does it:
it re-reads its PDO maps after the master writes them, answers each SYNC in OPERATIONAL with its
synchronous TPDOs, copies received RPDO data into its dictionary, and sends a boot-up after an
NMT reset (as a real node does).

Objects besides the communication ones: 0x2000 u32 (expedited SDO), 0x2001 DOMAIN (segmented
SDO), 0x2002 u32 SYNC counter (read-only, in TPDO1 by the test), 0x2003 u32 set by RPDO1.
"""

from __future__ import annotations

import json
import logging
import sys
import threading

import canopen
from canopen import objectdictionary
from canopen.objectdictionary import datatypes

from drivers.canbus import CanBusSettings, open_can_bus

logger = logging.getLogger("ladder.tests.canopen_slave_peer")

DEVICE_NAME = "ladder two-process test slave"
SYNC_COUNTER = 0x2002
RPDO_TARGET = 0x2003
_PDO_CONFIGURATION = range(0x1400, 0x1C00)


def _variable(
    name: str, index: int, subindex: int, data_type: int, access: str, default: object = None
) -> objectdictionary.ODVariable:
    variable = objectdictionary.ODVariable(name, index, subindex)
    variable.data_type = data_type
    variable.access_type = access
    variable.default = default
    return variable


def _pdo_records(dictionary: objectdictionary.ObjectDictionary, receive: bool) -> None:
    communication_base, mapping_base = (0x1400, 0x1600) if receive else (0x1800, 0x1A00)
    cob_base = 0x200 if receive else 0x180
    for number in range(4):
        communication = objectdictionary.ODRecord(
            f"{'Receive' if receive else 'Transmit'} PDO {number + 1} parameter",
            communication_base + number,
        )
        communication.add_member(
            _variable("Highest sub-index supported", communication.index, 0, datatypes.UNSIGNED8, "const", 5)
        )
        cob_id = (cob_base + 0x100 * number + 5) | 0x80000000  # disabled until the master maps it
        communication.add_member(
            _variable("COB-ID", communication.index, 1, datatypes.UNSIGNED32, "rw", cob_id)
        )
        communication.add_member(
            _variable("Transmission type", communication.index, 2, datatypes.UNSIGNED8, "rw", 255)
        )
        communication.add_member(
            _variable("Inhibit time", communication.index, 3, datatypes.UNSIGNED16, "rw", 0)
        )
        communication.add_member(
            _variable("Event timer", communication.index, 5, datatypes.UNSIGNED16, "rw", 0)
        )
        dictionary.add_object(communication)
        mapping = objectdictionary.ODRecord(
            f"{'Receive' if receive else 'Transmit'} PDO {number + 1} mapping",
            mapping_base + number,
        )
        mapping.add_member(
            _variable("Number of mapped objects", mapping.index, 0, datatypes.UNSIGNED8, "rw", 0)
        )
        for entry in range(1, 9):
            mapping.add_member(
                _variable(f"Mapped object {entry}", mapping.index, entry, datatypes.UNSIGNED32, "rw", 0)
            )
        dictionary.add_object(mapping)


def build_object_dictionary() -> objectdictionary.ObjectDictionary:
    """The dictionary both the slave and the master's RemoteNode use."""
    dictionary = objectdictionary.ObjectDictionary()
    dictionary.add_object(_variable("Device type", 0x1000, 0, datatypes.UNSIGNED32, "ro", 0x00020192))
    dictionary.add_object(
        _variable("Manufacturer device name", 0x1008, 0, datatypes.VISIBLE_STRING, "const", DEVICE_NAME)
    )
    dictionary.add_object(
        _variable("Producer heartbeat time", 0x1017, 0, datatypes.UNSIGNED16, "rw", 0)
    )
    dictionary.add_object(_variable("Test value", 0x2000, 0, datatypes.UNSIGNED32, "rw", 0))
    dictionary.add_object(_variable("Test blob", 0x2001, 0, datatypes.DOMAIN, "rw", b""))
    dictionary.add_object(_variable("SYNC counter", SYNC_COUNTER, 0, datatypes.UNSIGNED32, "ro", 0))
    dictionary.add_object(_variable("RPDO target", RPDO_TARGET, 0, datatypes.UNSIGNED32, "rw", 0))
    _pdo_records(dictionary, receive=True)
    _pdo_records(dictionary, receive=False)
    return dictionary


class SlavePeer:
    """The slave's own PDO, SYNC and boot-up work around a LocalNode."""

    def __init__(self, network: canopen.Network, node_id: int) -> None:
        self.network = network
        self.node = canopen.LocalNode(node_id, build_object_dictionary())
        network.add_node(self.node)
        self._lock = threading.Lock()
        self._maps_stale = True
        self._rpdo_subscriptions: list[int] = []
        self.node.add_write_callback(self._on_write)
        network.subscribe(0x80, self._on_sync)
        network.subscribe(0x000, self._on_nmt_command)

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        if index in _PDO_CONFIGURATION:
            # Write callbacks run before the value is stored: re-read the maps later.
            with self._lock:
                self._maps_stale = True

    def _refresh_maps(self) -> None:
        with self._lock:
            if not self._maps_stale:
                return
            self._maps_stale = False
        for cob_id in self._rpdo_subscriptions:
            self.network.unsubscribe(cob_id)  # read() below subscribes the maps afresh
        self._rpdo_subscriptions.clear()
        self.node.tpdo.read()  # from its own dictionary through the local SDO server
        self.node.rpdo.read()
        for pdo_map in self.node.rpdo.map.values():
            if pdo_map.enabled:
                pdo_map.callbacks = [self._on_rpdo]
                self._rpdo_subscriptions.append(pdo_map.cob_id)
        logger.info("PDO maps re-read")

    def _on_rpdo(self, pdo_map: canopen.pdo.PdoMap) -> None:
        for variable in pdo_map:
            self.node.set_data(variable.index, variable.subindex, variable.get_data())

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        try:
            self._refresh_maps()
            if self.node.nmt.state != "OPERATIONAL":
                return
            counter = self.node.sdo[SYNC_COUNTER].raw + 1
            self.node.set_data(SYNC_COUNTER, 0, counter.to_bytes(4, "little"))
            for pdo_map in self.node.tpdo.map.values():
                if pdo_map.enabled and pdo_map.trans_type is not None and 1 <= pdo_map.trans_type <= 240:
                    for variable in pdo_map:
                        variable.set_data(self.node.get_data(variable.index, variable.subindex))
                    pdo_map.transmit()
        except Exception:  # an exception here would stop the notifier thread silently
            logger.exception("SYNC handling failed")

    def _on_nmt_command(self, can_id: int, data: bytearray, timestamp: float) -> None:
        command, node_id = data[0], data[1]
        if node_id in (0, self.node.id) and command in (0x81, 0x82):
            with self._lock:
                self._maps_stale = True
            # Done here on the notifier thread, not on a timer: a timer thread racing the SDO
            # server over 0x1017 left the heartbeat reporting INITIALISING for good. The master
            # sees the boot-up anyway (it takes every heartbeat message through a callback).
            self.node.nmt.send_command(0x82)  # INITIALISING: sends the boot-up message
            self.node.nmt.send_command(0x80)  # PRE-OPERATIONAL: heartbeat from 0x1017 on


def main(argv: list[str]) -> int:
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    settings = CanBusSettings.from_mapping(json.loads(argv[1]), "bus settings argument")
    node_id = int(argv[2]) if len(argv) > 2 else 5
    network = canopen.Network(open_can_bus(settings))
    network.connect()
    SlavePeer(network, node_id)
    print("ready", flush=True)
    try:
        sys.stdin.read()  # runs until the test closes stdin or ends the process
    finally:
        network.disconnect()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
