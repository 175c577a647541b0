"""A cart pushed by one Modbus VFD, with a Modbus BMS: the single-axis loops of
:mod:`carts.single_axis` on :class:`drivers.modbus.ModbusDrive` and ``ModbusBattery``.

The VFD is described entirely by its register map in the config (``[traction.registers]``), so
another VFD model is a config change. Configs: ``carts/configs/modbus_vfd.real.toml`` (VFD on
RTU, BMS through a Modbus TCP gateway), ``carts/configs/modbus_vfd.bench.toml`` (both simulated
on loopback TCP in a child process).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from carts.config import read_cart_config
from carts.single_axis import SingleAxisCart, TractionSettings
from drivers.modbus.battery import ModbusBattery, ModbusBatterySettings
from drivers.modbus.drive import ModbusDrive, ModbusDriveSettings
from drivers.modbus.link import check_unit_ids


@dataclass(frozen=True)
class ModbusVfdConfig:
    """The config file: ``[cart]``, ``[traction]`` (the VFD), ``[battery]`` (the BMS, optional)."""

    traction: ModbusDriveSettings
    cart: TractionSettings = field(default_factory=TractionSettings)
    battery: ModbusBatterySettings | None = None


class ModbusVfdCart(SingleAxisCart):
    """One Modbus VFD traction drive and a Modbus BMS."""

    @classmethod
    def check_config(cls, config: Mapping[str, Any], source: str) -> ModbusVfdConfig:
        """The config read and checked; a ConfigError naming ``source``, table, key and value."""
        settings = read_cart_config(ModbusVfdConfig, config, source)
        links = {"traction": settings.traction.link}
        if settings.battery is not None:
            links["battery"] = settings.battery.link
        check_unit_ids(links, source)
        return settings

    def init(self) -> None:
        settings = self.check_config(self.config, "config")
        self.traction = settings.cart
        self.drive = ModbusDrive(settings.traction)
        self.drive.open()
        if settings.battery is not None:
            self.battery = ModbusBattery(settings.battery)
            self.battery.open()
