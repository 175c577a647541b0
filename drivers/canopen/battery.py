"""A CANopen BMS read by a slow loop: measurements arrive on one event-timer TPDO.

``open()`` (may block) resets the node's communication, waits for its boot-up, maps its TPDO
(state of charge, pack voltage, current, temperature; objects and scales from the settings),
sets the event timer to the settings' period and starts the node. ``read()`` only decodes the
latest TPDO received on the bus thread: it never waits. ``online`` is False once no TPDO has come
for ``stale_after`` (three periods by default).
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
    NMT_RESET_COMMUNICATION,
    NMT_START,
    CanOpenNetwork,
    configure_pdo,
    pdo_entry,
    sdo_download,
)
from drivers.canopen.settings import CanOpenBatterySettings

logger = logging.getLogger("ladder.drivers.canopen.battery")

EVENT_DRIVEN = 254


class CanOpenBattery(Battery):
    """A BMS on a :class:`CanOpenNetwork` (implements :class:`Battery`)."""

    def __init__(self, network: CanOpenNetwork, settings: CanOpenBatterySettings) -> None:
        self.network = network
        self.settings = settings
        self.name = settings.display_name
        self._who = f"battery '{self.name}' (node {settings.node_id})"
        self._opened = False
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

    def open(self) -> None:
        """Boot, configure and start the BMS; waits for its first measurement."""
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
        self._format = struct.Struct(
            "<" + "".join(struct_code(object_dictionary, index, self._who) for index in self._indexes)
        )
        node = self.network.remote_node(settings.node_id, object_dictionary)
        node.sdo.RESPONSE_TIMEOUT = settings.sdo_timeout_s
        watch = self.network.watch(settings.node_id)
        cob_id = 0x180 + 0x100 * (settings.tpdo_number - 1) + settings.node_id
        self.network.subscribe(cob_id, self._on_tpdo, f"TPDO of {self.name}")
        watch.bootup_seen.clear()
        self.network.send_nmt(NMT_RESET_COMMUNICATION, settings.node_id)
        if not watch.bootup_seen.wait(settings.boot_timeout_s):
            raise DriverError(
                f"{self._who} on {self.network.description} sent no boot-up within "
                f"{settings.boot_timeout_s:g} s of an NMT reset"
            )
        if 0x1017 in object_dictionary:
            sdo_download(node, 0x1017, 0, struct.pack("<H", settings.heartbeat_period_ms), self._who)
        configure_pdo(
            node,
            0x1800 + settings.tpdo_number - 1,
            0x1A00 + settings.tpdo_number - 1,
            cob_id,
            EVENT_DRIVEN,
            [pdo_entry(object_dictionary, index) for index in self._indexes],
            self._who,
            event_timer_ms=settings.period_ms,
        )
        self._received.clear()
        self.network.send_nmt(NMT_START, settings.node_id)
        if not self._received.wait(settings.boot_timeout_s):
            raise DriverError(f"{self._who}: started, but sent no measurement within "
                              f"{settings.boot_timeout_s:g} s")
        self._opened = True
        self.read()
        logger.info("%s open on %s", self._who, self.network.description)

    def _on_tpdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        self._latest = (bytes(data), time.monotonic())
        self._tpdos += 1
        self._received.set()

    def read(self) -> None:
        """Decode the latest measurement; no bus access."""
        latest = self._latest
        now = time.monotonic()
        if not self._opened or latest is None:
            self._online = False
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
        self._online = now - received <= self.settings.stale_after_s

    def close(self) -> None:
        """Stop using the BMS (it keeps running); idempotent."""
        self._opened = False
        self._online = False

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
        """TPDOs received, age of the last measurement, short frames."""
        last = self._last_measurement
        return {
            "node_id": self.settings.node_id,
            "online": self._online,
            "tpdo_received": self._tpdos,
            "short_tpdo": self._short,
            "measurement_age_s": None if last is None else time.monotonic() - last,
        }
