"""Modbus TCP/RTU drives (velocity VFDs, position servos) and batteries described by register maps,
and their simulated peers."""

from drivers.modbus.battery import ModbusBattery, ModbusBatterySettings
from drivers.modbus.drive import ModbusDrive, ModbusDriveSettings
from drivers.modbus.link import ModbusLinkSettings, check_unit_ids
from drivers.modbus.position import ModbusPositionDrive, ModbusPositionDriveSettings
from drivers.modbus.registers import (
    BatteryRegisterMap,
    DriveRegisterMap,
    ModbusError,
    ModbusExceptionError,
    ModbusLinkError,
    ModbusNoAnswerError,
    RegisterSpec,
    RegisterValueError,
    ServoRegisterMap,
)
from drivers.units import DriveUnits

#: The tables of a cart's config these settings read, in the order the plugin guide shows them
#: (the cart chooses the table names: ``[traction]`` and ``[battery]`` in ``modbus_vfd``,
#: ``[steering]`` for the servo in ``modbus_steer``).
KEY_TABLES = (
    ("drive", ModbusDriveSettings),
    ("servo", ModbusPositionDriveSettings),
    ("battery", ModbusBatterySettings),
    ("drive / servo / battery `.link`", ModbusLinkSettings),
    ("drive `.registers`", DriveRegisterMap),
    ("servo `.registers`", ServoRegisterMap),
    ("battery `.registers`", BatteryRegisterMap),
    ("servo `.units`", DriveUnits),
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
    "ModbusPositionDrive",
    "ModbusPositionDriveSettings",
    "RegisterSpec",
    "RegisterValueError",
    "ServoRegisterMap",
    "check_unit_ids",
]
