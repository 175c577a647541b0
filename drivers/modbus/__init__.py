"""Modbus TCP/RTU drives and batteries described by register maps, and their simulated peers."""

from drivers.modbus.battery import ModbusBattery, ModbusBatterySettings
from drivers.modbus.drive import ModbusDrive, ModbusDriveSettings
from drivers.modbus.link import ModbusLinkSettings, check_unit_ids
from drivers.modbus.registers import (
    BatteryRegisterMap,
    DriveRegisterMap,
    ModbusError,
    ModbusExceptionError,
    ModbusLinkError,
    ModbusNoAnswerError,
    RegisterSpec,
    RegisterValueError,
)

#: The tables of a cart's config these settings read, in the order the plugin guide shows them
#: (the cart chooses the table names: ``[traction]`` and ``[battery]`` in ``modbus_vfd``).
KEY_TABLES = (
    ("drive", ModbusDriveSettings),
    ("battery", ModbusBatterySettings),
    ("drive / battery `.link`", ModbusLinkSettings),
    ("drive `.registers`", DriveRegisterMap),
    ("battery `.registers`", BatteryRegisterMap),
    ("register", RegisterSpec),
)

__all__ = [
    "BatteryRegisterMap",
    "DriveRegisterMap",
    "ModbusBattery",
    "ModbusBatterySettings",
    "ModbusDrive",
    "ModbusDriveSettings",
    "ModbusError",
    "ModbusExceptionError",
    "ModbusLinkError",
    "ModbusLinkSettings",
    "ModbusNoAnswerError",
    "RegisterSpec",
    "RegisterValueError",
    "check_unit_ids",
]
