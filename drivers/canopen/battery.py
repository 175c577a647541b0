"""A CANopen BMS read by a slow loop: measurements arrive on one event-timer TPDO.

``open()`` (may block) checks the node's identity when the settings name it, resets the node's
communication, waits for its boot-up, sets its heartbeat (``heartbeat_period_ms``, 0x1017), maps
its TPDO (state of charge, pack voltage, current, temperature; objects and scales from the
settings), sets the event timer to the settings' period and starts the node. ``read()`` only
decodes the latest TPDO received on the bus thread: it never waits.

Identity: BMS device profiles vary (CiA 418, a manufacturer's own, or none), so nothing is
assumed: ``device_type`` (the whole of 0x1000), ``vendor_id`` and ``product_code`` (0x1018:01 /
:02) are each checked only when given, before anything is written to the node (see
:func:`~drivers.canopen.network.reset_communication`); a mismatch is a
:class:`~drivers.canopen.network.WrongDeviceError` naming the values found and expected.

``online`` is False, with ``offline_reason`` in ``diagnostics()``, once no TPDO has come for
``stale_after`` (three periods by default), and whenever the network's supervision
(:class:`~drivers.canopen.network.NodeSupervisor`) finds the BMS lost: a boot-up, a heartbeat
that is not OPERATIONAL, or, when it has a heartbeat period, no heartbeat for
``heartbeat_timeout`` (1.5 periods by default). A lost BMS is set up and started again by a
background thread once it is heard again (retried every ``recovery_retry_s``); it is online again
with its first measurement after that.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from typing import Any

from drivers.base import Battery, DriverError
from drivers.canopen.drive import load_object_dictionary, struct_code
from drivers.canopen.network import (
    DEVICE_TYPE,
    NMT_START,
    CanOpenNetwork,
    NodeSupervisor,
    WrongDeviceError,
    check_vendor_and_product,
    configure_pdo,
    described_nmt_state,
    pdo_entry,
    read_unsigned32,
    reset_communication,
    sdo_download,
)
from drivers.canopen.settings import CanOpenBatterySettings

logger = logging.getLogger("ladder.drivers.canopen.battery")

EVENT_DRIVEN = 254
#: The keys of :meth:`CanOpenBattery.diagnostics` a dashboard shows first, in order.
BATTERY_SUMMARY = (
    "state", "offline_reason", "last_loss_reason", "state_of_charge", "voltage", "current", "temperature",
    "nmt_state", "last_emcy",
)
_SHOWN_WHEN_SET = ("offline_reason", "last_loss_reason", "last_emcy")


class CanOpenBattery(Battery):
    """A BMS on a :class:`CanOpenNetwork` (implements :class:`Battery`)."""

    def __init__(self, network: CanOpenNetwork, settings: CanOpenBatterySettings) -> None:
        self.network = network
        self.settings = settings
        self.name = settings.display_name
        self._who = f"battery '{self.name}' (node {settings.node_id})"
        self._opened = False
        self._closing = False
        self._node: Any = None
        self._watch: Any = None
        self._supervisor: NodeSupervisor | None = None
        self._object_dictionary: Any = None
        self._online_since = 0.0  # measurements received before this are not taken
        self._started_at = 0.0  # just before the last NMT start
        self._offline_reason: str | None = "not opened"
        self._latest: tuple[bytes, float] | None = None
        self._format: struct.Struct | None = None
        self._received = threading.Event()
        self._online = False
        self._state_of_charge = 0.0
        self._voltage = 0.0
        self._current = 0.0
        self._temperature = 0.0
        self._last_measurement: float | None = None
        self._tpdos = 0
        self._short = 0

    @property
    def _indexes(self) -> tuple[int, int, int, int]:
        settings = self.settings
        return (
            settings.state_of_charge_index,
            settings.voltage_index,
            settings.current_index,
            settings.temperature_index,
        )

    @property
    def _cob_id(self) -> int:
        return 0x180 + 0x100 * (self.settings.tpdo_number - 1) + self.settings.node_id

    def open(self) -> None:
        """Identify, boot, configure and start the BMS; waits for its first measurement."""
        if self._opened:
            return
        settings = self.settings
        self.network.open()
        object_dictionary = load_object_dictionary(settings.eds, settings.node_id, self._who)
        missing = [
            index
            for index in (*self._indexes, 0x1800 + settings.tpdo_number - 1, 0x1A00 + settings.tpdo_number - 1)
            if index not in object_dictionary
        ]
        if missing:
            names = ", ".join(f"0x{index:04X}" for index in missing)
            raise DriverError(f"{self._who}: EDS {settings.eds!r} lacks object(s) {names}")
        if settings.heartbeat_period_ms and 0x1017 not in object_dictionary:
            raise DriverError(
                f"{self._who}: heartbeat_period_ms is {settings.heartbeat_period_ms} but EDS "
                f"{settings.eds!r} has no producer heartbeat time 0x1017"
            )
        self._format = struct.Struct(
            "<" + "".join(struct_code(object_dictionary, index, self._who) for index in self._indexes)
        )
        self._object_dictionary = object_dictionary
        node = self.network.remote_node(settings.node_id, object_dictionary)
        node.sdo.RESPONSE_TIMEOUT = settings.sdo_timeout_s
        node.sdo.MAX_RETRIES = settings.sdo_tries  # the library counts tries, not retries
        self._node = node
        self._watch = self.network.watch(settings.node_id, self._who)
        if self._supervisor is None:  # subscribed once, also when opened again after close()
            self.network.subscribe(self._cob_id, self._on_tpdo, f"TPDO of {self.name}")
        self._closing = False
        self._boot_and_configure()
        supervisor = self.network.supervise(
            settings.node_id,
            who=self._who,
            timeout_s=settings.heartbeat_timeout_s,
            on_change=self._on_supervision,
            recover=self._boot_and_configure,
            retry_s=settings.recovery_retry_s,
        )
        supervisor.start()
        self._supervisor = supervisor
        self._online_since = self._started_at
        self._offline_reason = None
        self._opened = True
        self.read()
        logger.info("%s open on %s", self._who, self.network.description)

    def _identify(self) -> None:
        settings = self.settings
        who = f"{self._who} on {self.network.description}"
        if settings.device_type is not None:
            found = read_unsigned32(self._node, DEVICE_TYPE, 0, who)
            if found != settings.device_type:
                raise WrongDeviceError(
                    f"{who}: node {settings.node_id} has device type 0x{found:08X} (0x1000), the "
                    f"configuration expects device_type = 0x{settings.device_type:08X}"
                )
        check_vendor_and_product(self._node, who, settings.vendor_id, settings.product_code)

    def _boot_and_configure(self) -> None:
        """Identify, reset communication, wait for boot-up, configure, start, wait for data; blocks."""
        settings = self.settings
        node = self._node
        identify = None
        if settings.device_type is not None or settings.vendor_id is not None or settings.product_code is not None:
            identify = self._identify
        if not reset_communication(self.network, node, self._watch, settings.boot_timeout_s, identify):
            raise DriverError(
                f"{self._who} on {self.network.description} sent no boot-up within "
                f"{settings.boot_timeout_s:g} s of an NMT reset"
            )
        if 0x1017 in self._object_dictionary:
            sdo_download(node, 0x1017, 0, struct.pack("<H", settings.heartbeat_period_ms), self._who)
        configure_pdo(
            node,
            0x1800 + settings.tpdo_number - 1,
            0x1A00 + settings.tpdo_number - 1,
            self._cob_id,
            EVENT_DRIVEN,
            [pdo_entry(self._object_dictionary, index) for index in self._indexes],
            self._who,
            event_timer_ms=settings.period_ms,
        )
        if self._closing:
            raise DriverError(f"{self._who}: closed while being configured; not started")
        self._received.clear()
        self._started_at = time.monotonic()
        self.network.send_nmt(NMT_START, settings.node_id)
        if not self._received.wait(settings.boot_timeout_s):
            raise DriverError(f"{self._who}: started, but sent no measurement within "
                              f"{settings.boot_timeout_s:g} s")

    def _on_supervision(self, lost: bool, reason: str) -> None:
        """The network's supervisor found the BMS lost (it logs that), or it came back."""
        if lost:
            self._online = False
            self._offline_reason = reason
        else:
            self._online_since = self._started_at

    def _on_tpdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        self._latest = (bytes(data), time.monotonic())
        self._tpdos += 1
        self._received.set()

    def read(self) -> None:
        """Decode the latest measurement; no bus access."""
        if not self._opened:
            self._online = False
            return
        latest = self._latest
        now = time.monotonic()
        if not self._supervisor.check(now):  # calls _on_supervision on a loss or a recovery
            self._online = False
            self._offline_reason = self._supervisor.reason
            return
        if latest is None or latest[1] < self._online_since:
            self._online = False
            self._offline_reason = "no measurement since it was started"
            return
        data, received = latest
        if len(data) < self._format.size:
            self._short += 1
        else:
            soc, voltage, current, temperature = self._format.unpack(data[: self._format.size])
            settings = self.settings
            self._state_of_charge = max(0.0, min(100.0, soc * settings.state_of_charge_scale))
            self._voltage = voltage * settings.voltage_scale
            self._current = current * settings.current_scale
            self._temperature = temperature * settings.temperature_scale
            self._last_measurement = received
        age = now - received
        self._online = age <= self.settings.stale_after_s
        self._offline_reason = None if self._online else f"no measurement for {age * 1000:.0f} ms"

    def close(self) -> None:
        """Stop using the BMS (it keeps running); idempotent."""
        was_open, self._opened = self._opened, False
        self._closing = True
        self._online = False
        if self._supervisor is not None:
            self._supervisor.close()
        if was_open:
            self._offline_reason = "closed"
            self._watch.emergency_episode.ended("given up: battery closed")

    @property
    def online(self) -> bool:
        return self._online

    @property
    def state_of_charge(self) -> float:
        return self._state_of_charge

    @property
    def voltage(self) -> float:
        return self._voltage

    @property
    def current(self) -> float:
        return self._current

    @property
    def temperature(self) -> float:
        return self._temperature

    def diagnostics(self) -> dict[str, Any]:
        """State, measurements, TPDOs received, age of the last measurement, why it is offline.

        Decoded for people as the dashboard shows them: ``nmt_state`` is ``{"value": 5, "text":
        "OPERATIONAL"}``, ``last_emcy`` the last EMCY code with its CiA 301 meaning; ``summary``
        names the keys shown first (why it is offline, and the last EMCY, only when there is one).
        """
        last = self._last_measurement
        supervisor = self._supervisor
        watch = self._watch
        emergencies = list(watch.emergencies) if watch is not None else []
        values: dict[str, Any] = {
            "node_id": self.settings.node_id,
            "state": "online" if self._online else "offline",
            "online": self._online,
            "offline_reason": None if self._online else self._offline_reason,
            "state_of_charge": self._state_of_charge,
            "voltage": self._voltage,
            "current": self._current,
            "temperature": self._temperature,
            "tpdo_received": self._tpdos,
            "short_tpdo": self._short,
            "measurement_age_s": None if last is None else time.monotonic() - last,
            "nmt_state": described_nmt_state(watch.nmt_state if watch is not None else None),
            "last_emcy": emergencies[-1].described() if emergencies else None,
            "emcy_received": watch.emergencies_received if watch is not None else 0,
        }
        if supervisor is not None:
            supervision = supervisor.diagnostics()
            for key in ("heartbeat_age_s", "last_loss_reason", "recovering"):
                values[key] = supervision[key]
            values["lost"] = supervision["losses"]
            values["recovered"] = supervision["recoveries"]
            values["recovery_failed"] = supervision["recovery_failures"]
        if not self.settings.heartbeat_period_ms and values["nmt_state"]["value"] is not None:
            # Its last NMT message is mostly its boot-up, long before it was started: not its state.
            heard = values["nmt_state"]["text"]
            values["nmt_state"]["text"] = f"not watched: this BMS sends no heartbeat (last heard: {heard})"
        summary = [key for key in BATTERY_SUMMARY if key not in _SHOWN_WHEN_SET or values.get(key) is not None]
        return {"summary": summary, **values}
