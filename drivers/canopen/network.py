"""One CAN network: the bus, the ``canopen.Network``, SYNC, the controller heartbeat, supervision.

A :class:`CanOpenNetwork` is shared by every drive and battery on one bus. Drives attach to it;
it records each node's heartbeats, boot-ups and EMCY messages as they arrive (on the bus's
receive thread) so that drivers can take them in from their loop without waiting.

Per control tick the cart's loop calls, in this order::

    for drive in drives: drive.read()     # latest TPDO data, heartbeat age, EMCY queue
    ...decide, drive.set_velocity(...), drive.enable() ...
    for drive in drives: drive.write()    # one RPDO each, one CiA 402 step each
    network.send_sync()                   # one SYNC for all drives on the bus

The drives act on the RPDOs at that SYNC and answer with their TPDOs, which the next tick's
``read()`` takes in: feedback is one tick old, as on any SYNC-driven CANopen bus.

Bus errors: :meth:`send` and :meth:`send_sync` swallow ``can.CanError`` and ``OSError``, count
them in :meth:`diagnostics` and log them (the first and then every hundredth), so a bus fault
never raises into a loop thread. A drive whose bus is gone goes OFFLINE when its heartbeats stop.
"""

from __future__ import annotations

import collections
import logging
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import canopen

from drivers.base import DriverError
from drivers.canbus import open_can_bus
from drivers.canopen.settings import CanOpenNetworkSettings

logger = logging.getLogger("ladder.drivers.canopen")

NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
NMT_OPERATIONAL_STATE = 0x05
_EMCY = struct.Struct("<HB5s")


@dataclass
class EmergencyMessage:
    """One EMCY frame as received."""

    code: int
    register: int
    data: bytes
    time: float  # time.monotonic() at reception

    @property
    def text(self) -> str:
        return canopen.emcy.EmcyError(self.code, self.register, self.data, self.time).get_desc()


@dataclass
class NodeWatch:
    """What the network has heard from one node, updated on the receive thread."""

    node_id: int
    last_heartbeat: float | None = None  # time.monotonic() of the last heartbeat or boot-up
    nmt_state: int | None = None  # the last heartbeat's state byte (0 is a boot-up)
    bootups: int = 0
    heartbeats: int = 0
    bootup_seen: threading.Event = field(default_factory=threading.Event)
    heartbeat_seen: threading.Event = field(default_factory=threading.Event)
    emergencies: collections.deque[EmergencyMessage] = field(
        default_factory=lambda: collections.deque(maxlen=64)
    )

    def on_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        if not data:
            return
        self.last_heartbeat = time.monotonic()
        self.nmt_state = data[0] & 0x7F
        self.heartbeats += 1
        if self.nmt_state == 0:
            self.bootups += 1
            self.bootup_seen.set()
        self.heartbeat_seen.set()

    def on_emergency(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) < 8:
            data = bytes(data) + bytes(8 - len(data))
        code, register, extra = _EMCY.unpack(bytes(data[:8]))
        self.emergencies.append(EmergencyMessage(code, register, extra, time.monotonic()))


def _guarded(callback: Any, what: str) -> Any:
    """Wrap a receive callback so an exception is logged instead of killing the notifier."""

    def guarded(can_id: int, data: bytes, timestamp: float) -> None:
        try:
            callback(can_id, data, timestamp)
        except Exception:  # noqa: BLE001 - a listener exception stops all reception
            logger.exception("error handling %s frame 0x%03X", what, can_id)

    return guarded


class CanOpenNetwork:
    """The controller's side of one CAN network, shared by the drivers on it."""

    def __init__(self, settings: CanOpenNetworkSettings, bus: can.BusABC | None = None) -> None:
        """``bus``: an already-open python-can bus to use instead of opening one from settings."""
        self.settings = settings
        self._given_bus = bus
        self.network: canopen.Network | None = None
        self._watches: dict[int, NodeWatch] = {}
        self._subscriptions: list[tuple[int, Any]] = []
        self._controller_heartbeat: Any = None
        self._lock = threading.Lock()
        self.send_errors = 0
        self.frames_sent = 0
        self.syncs_sent = 0
        self.last_send_error: str | None = None

    @property
    def description(self) -> str:
        return f"{self.settings.bus.interface}:{self.settings.bus.channel}"

    def open(self) -> None:
        """Open the bus and start the controller heartbeat; idempotent.

        Raises :class:`drivers.canbus.CanBusError` naming the bus when it cannot be opened.
        """
        if self.network is not None:
            return
        bus = self._given_bus
        if bus is None:
            bus = open_can_bus(self.settings.bus)  # CanBusError (a DriverError) says why not
        network = canopen.Network(bus)
        network.connect()
        self.network = network
        if self.settings.controller_heartbeat_ms:
            self._controller_heartbeat = network.send_periodic(
                0x700 + self.settings.controller_node_id,
                bytes([NMT_OPERATIONAL_STATE]),
                self.settings.controller_heartbeat_ms / 1000.0,
            )
        logger.info("CANopen network %s open", self.description)

    def close(self) -> None:
        """Stop the controller heartbeat and release the bus; idempotent."""
        network, self.network = self.network, None
        if network is None:
            return
        if self._controller_heartbeat is not None:
            self._controller_heartbeat.stop()
            self._controller_heartbeat = None
        for can_id, callback in self._subscriptions:
            try:
                network.unsubscribe(can_id, callback)
            except (KeyError, ValueError):
                pass
        self._subscriptions.clear()
        try:
            network.disconnect()
        except (can.CanError, OSError) as error:
            logger.warning("closing CAN bus %s: %s", self.description, error)
        if self._given_bus is not None:
            self._given_bus = None
        logger.info("CANopen network %s closed", self.description)

    def __enter__(self) -> CanOpenNetwork:
        self.open()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _require_open(self) -> canopen.Network:
        if self.network is None:
            raise DriverError(f"CANopen network {self.description} is not open")
        return self.network

    def subscribe(self, can_id: int, callback: Any, what: str) -> None:
        """Call ``callback(can_id, data, timestamp)`` on the receive thread for each frame."""
        network = self._require_open()
        guarded = _guarded(callback, what)
        network.subscribe(can_id, guarded)
        self._subscriptions.append((can_id, guarded))

    def watch(self, node_id: int) -> NodeWatch:
        """The record of heartbeats, boot-ups and EMCYs of ``node_id`` (created on first call)."""
        with self._lock:
            watch = self._watches.get(node_id)
            if watch is None:
                watch = NodeWatch(node_id)
                self._watches[node_id] = watch
                self.subscribe(0x700 + node_id, watch.on_heartbeat, "heartbeat")
                self.subscribe(0x080 + node_id, watch.on_emergency, "EMCY")
            return watch

    def remote_node(self, node_id: int, object_dictionary: Any) -> canopen.RemoteNode:
        """The library's remote node for SDO access (added to the network on first call)."""
        network = self._require_open()
        with self._lock:
            node = network.nodes.get(node_id)
            if node is None:
                node = canopen.RemoteNode(node_id, object_dictionary)
                network.add_node(node)
            return node

    def send(self, can_id: int, data: bytes | bytearray | Sequence[int]) -> bool:
        """Send one frame; False (counted, logged) when the bus refused it."""
        network = self.network
        if network is None:
            return False
        try:
            network.send_message(can_id, data)
        except (can.CanError, OSError, RuntimeError) as error:
            self.send_errors += 1
            self.last_send_error = f"{type(error).__name__}: {error}"
            if self.send_errors == 1 or self.send_errors % 100 == 0:
                logger.warning(
                    "CAN bus %s: send of 0x%03X failed (%d so far): %s",
                    self.description,
                    can_id,
                    self.send_errors,
                    error,
                )
            return False
        self.frames_sent += 1
        return True

    def send_nmt(self, command: int, node_id: int) -> bool:
        """Send an NMT command to one node (0: all nodes)."""
        return self.send(0x000, bytes([command, node_id]))

    def send_sync(self) -> bool:
        """Send one SYNC (call once per control tick, after the drives' ``write()``)."""
        sent = self.send(0x080, b"")
        if sent:
            self.syncs_sent += 1
        return sent

    def diagnostics(self) -> dict[str, Any]:
        """Bus-level counters: frames and SYNCs sent, send errors, receive thread health."""
        network = self.network
        notifier = network.notifier if network is not None else None
        receiving = notifier is not None and notifier.exception is None
        return {
            "bus": self.description,
            "open": network is not None,
            "receiving": receiving,
            "frames_sent": self.frames_sent,
            "syncs_sent": self.syncs_sent,
            "send_errors": self.send_errors,
            "last_send_error": self.last_send_error,
        }


def sdo_download(node: canopen.RemoteNode, index: int, subindex: int, data: bytes, who: str) -> None:
    """Write one object over SDO; a :class:`DriverError` naming ``who`` and the object on failure."""
    try:
        node.sdo.download(index, subindex, data)
    except canopen.SdoAbortedError as error:
        raise DriverError(
            f"{who}: SDO write of 0x{index:04X}:{subindex:02X} refused, abort code "
            f"0x{error.code:08X} ({error})"
        ) from error
    except (canopen.SdoCommunicationError, can.CanError, OSError) as error:
        raise DriverError(
            f"{who}: SDO write of 0x{index:04X}:{subindex:02X} failed: {error}"
        ) from error


def pdo_entry(object_dictionary: Any, index: int, subindex: int = 0) -> int:
    """The 32-bit PDO mapping entry for an object (its length from the object dictionary)."""
    variable = object_dictionary[index]
    if not isinstance(variable, canopen.objectdictionary.ODVariable):
        variable = variable[subindex]
    return index << 16 | subindex << 8 | len(variable)


def configure_pdo(
    node: canopen.RemoteNode,
    communication_index: int,
    mapping_index: int,
    cob_id: int,
    transmission_type: int,
    entries: Sequence[int],
    who: str,
    event_timer_ms: int | None = None,
) -> None:
    """Map a PDO over SDO the CiA 301 way: invalidate, map, set type, validate."""
    sdo_download(node, communication_index, 1, struct.pack("<I", cob_id | 0x8000_0000), who)
    sdo_download(node, communication_index, 2, struct.pack("<B", transmission_type), who)
    if event_timer_ms is not None:
        sdo_download(node, communication_index, 5, struct.pack("<H", event_timer_ms), who)
    sdo_download(node, mapping_index, 0, b"\x00", who)
    for subindex, entry in enumerate(entries, start=1):
        sdo_download(node, mapping_index, subindex, struct.pack("<I", entry), who)
    sdo_download(node, mapping_index, 0, struct.pack("<B", len(entries)), who)
    sdo_download(node, communication_index, 1, struct.pack("<I", cob_id), who)
