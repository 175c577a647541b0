"""A battery management system read over Modbus, described by a :class:`BatteryRegisterMap`.

Each ``read()`` takes the measurements the background exchange last published and wakes it for
the next ones (so values are one loop period old at most, and the 5 Hz loop never waits on the
bus). ``online`` is false when the last measurement is older than ``stale_after_s``.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, ClassVar

from drivers.base import Battery, DriveNotFoundError
from drivers.config import Range, setting, settings_from_mapping
from drivers.modbus.link import ExchangeWorker, ModbusLink, ModbusLinkSettings
from drivers.modbus.registers import BatteryRegisterMap, ModbusLinkError, plan_reads

logger = logging.getLogger("ladder.drivers.modbus")


@dataclass(frozen=True)
class ModbusBatterySettings:
    """A Modbus BMS: name, link and register map."""

    RANGES: ClassVar[dict[str, Range]] = {"stale_after_s": Range(0, minimum_exclusive=True)}

    name: str = setting("modbus-bms", doc="its name in messages, logs and diagnostics")
    link: ModbusLinkSettings = setting(factory=lambda: ModbusLinkSettings(device_id=2), doc="how to reach it (`.link`, rows below): with no `link` table unit 2, with one its `device_id` (1 unless given)")
    registers: BatteryRegisterMap = setting(factory=BatteryRegisterMap, doc="where it keeps its measurements (`.registers`, rows below)")
    stale_after_s: float = setting(1.0, unit="s", doc="the last measurement older than this: the BMS reads offline (`online` false)")

    @classmethod
    def from_mapping(cls, mapping: Any, where: str = "modbus battery") -> ModbusBatterySettings:
        """Settings from a TOML table or dict; a clear :class:`ConfigError` on bad input."""
        return settings_from_mapping(cls, mapping, where)


class ModbusBattery(Battery):
    """State of charge, voltage, current and temperature from a BMS's registers."""

    def __init__(self, settings: ModbusBatterySettings) -> None:
        self.settings = settings
        self.name = settings.name
        self._named = settings.registers.named_registers()
        self._plan = plan_reads(self._named, self._named)
        self._link = ModbusLink(self.name, settings.link)
        self._worker = ExchangeWorker(self._link, self._exchange, lambda: None)
        self._lock = threading.Lock()
        self._published: dict[str, float] = {}
        self._published_time = 0.0
        self._values: dict[str, float] = {}
        self._time = 0.0

    def open(self) -> None:
        """Connect and take a first measurement; raises DriveNotFoundError or ModbusExceptionError."""
        try:
            self._link.connect()
            self._exchange()
        except ModbusLinkError as error:
            self._link.close()
            raise DriveNotFoundError(str(error)) from error
        except Exception:
            self._link.close()
            raise
        self._worker.start()
        self.read()

    def _exchange(self) -> None:
        values: dict[str, float] = {}
        for span in self._plan:
            words = self._link.read_span(span)
            for name in span.names:
                spec = self._named[name]
                start = spec.address - span.address
                values[name] = spec.decode(words[start : start + spec.count])
        with self._lock:
            self._published = values
            self._published_time = time.monotonic()

    def read(self) -> None:
        with self._lock:
            self._values, self._time = dict(self._published), self._published_time
        self._worker.wake()

    def close(self) -> None:
        self._worker.stop()
        self._link.close()

    @property
    def online(self) -> bool:
        return bool(self._values) and time.monotonic() - self._time <= self.settings.stale_after_s

    def _value(self, name: str) -> float:
        return self._values.get(name, float("nan"))

    @property
    def state_of_charge(self) -> float:
        return self._value("state_of_charge")

    @property
    def voltage(self) -> float:
        return self._value("voltage")

    @property
    def current(self) -> float:
        return self._value("current")

    @property
    def temperature(self) -> float:
        return self._value("temperature")

    def diagnostics(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "link": self.settings.link.describe(),
            "online": self.online,
            **self._worker.snapshot(),
        }
