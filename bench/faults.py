"""Faults a scenario injects into the bench's simulators, and what it can observe of them.

Each simulator of a bench config (``[[bench.simulator]]``) holds devices, each of a kind with its
own set of faults and its own observable keys:

========================  ====================================================================
device kind               faults (arguments)
========================  ====================================================================
``canopen drive``         ``heartbeat_stop`` / ``heartbeat_resume``, ``emcy`` (code, register),
                          ``fault`` (code), ``nmt_stop`` (state), ``reboot``, ``follow_error``
                          (offset_rpm) / ``follow_resume``, ``silence`` / ``resume``,
                          ``cable_cut`` / ``cable_restore``, ``sto`` / ``sto_release``
``canopen bms``           ``state_of_charge`` (percent), ``voltage_sag`` (volts) /
                          ``voltage_restore``, ``silence`` / ``resume``, ``heartbeat_stop`` /
                          ``heartbeat_resume``, ``emcy`` (code, register), ``nmt_stop`` (state),
                          ``reboot``, ``cable_cut`` / ``cable_restore``
``modbus server``         ``server_down`` / ``server_up``, ``slow`` (ms) / ``slow_end``,
                          ``silence`` / ``silence_end``
``modbus drive``          ``fault`` (code), ``stall`` / ``stall_end``, ``exception`` (register,
                          code) / ``exception_end``, ``silence`` / ``silence_end``, ``sto`` /
                          ``sto_release``
``modbus servo``          ``fault`` (code), ``stall`` / ``stall_end``, ``following_error``,
                          ``limit`` (side) / ``limit_end``, ``exception`` (register, code) /
                          ``exception_end``, ``silence`` / ``silence_end``
``modbus bms``            ``state_of_charge`` (percent), ``voltage_sag`` (volts) /
                          ``voltage_restore``, ``exception`` (register, code) /
                          ``exception_end``, ``silence`` / ``silence_end``
``serial controller``     ``garbage`` / ``garbage_end``, ``disconnect`` / ``reconnect``,
                          ``error_reply`` (to, reply) / ``error_reply_end``, ``silence`` /
                          ``silence_end``
``serial axis``           ``axis_error`` (code), ``stall`` / ``stall_end``
========================  ====================================================================

A fault with an end (``heartbeat_stop`` ends with ``heartbeat_resume``) can be given a duration
by the scenario; the end is injected then. Devices are named ``SIMULATOR:DEVICE``: a CANopen
node is ``drive<N>`` / ``bms<N>``, or the ``name`` (or table name) of the cart's table whose
``node_id`` is N (``can:left``); a Modbus simulator has ``server``, ``drive``, ``servo`` and ``bms``; a serial
one ``controller``, ``axis0`` and ``axis1``; a Modbus servo is ``servo``.

:class:`BenchVocabulary` checks a fault or an observed key against a bench config before anything
starts (errors name the key and list what there is); ``make_control`` gives the object that
carries faults out on running simulators and reads their devices (``observe``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from bench.kinds import (
    BUILT_IN_DEVICE_KINDS,
    REQUIRED,
    Argument,
    Device,
    DeviceKind,
    FaultKind,
    device_kind,
    simulator_kind,
)
from drivers.config import ConfigError, Range, key_text

logger = logging.getLogger("ladder.bench")

_CODE_16 = Range(0, 0xFFFF)
_PERCENT = Range(0, 100)
_NMT_STATES = ("stopped", "pre-operational")
_EXCEPTION_CODES = (1, 2, 3, 4, 5, 6, 7, 8, 10, 11)


def _kinds(*kinds: FaultKind) -> dict[str, FaultKind]:
    return {kind.name: kind for kind in kinds}


_NODE_FAULTS = (
    FaultKind("heartbeat_stop", "the node stops producing heartbeats (all else keeps working)",
              ends="heartbeat_resume"),
    FaultKind("heartbeat_resume", "the node produces heartbeats again"),
    FaultKind("emcy", "the node sends an EMCY and goes on as it was (a warning)",
              (Argument("code", int, range=_CODE_16), Argument("register", int, 0x01, Range(0, 0xFF)))),
    FaultKind("nmt_stop", "the node leaves OPERATIONAL on its own, as CANopenNode does when its error "
                          "register is set", (Argument("state", str, "pre-operational", choices=_NMT_STATES),)),
    FaultKind("reboot", "the node restarts: boot-up, PRE-OPERATIONAL, power-on values"),
    FaultKind("silence", "the node's power goes: it answers and sends nothing", ends="resume"),
    FaultKind("resume", "the node's power comes back: it boots afresh"),
    FaultKind("cable_cut", "the node's CAN cable is cut: powered, it runs on but hears and says nothing "
                           "(a drive acts on its 0x1016 timeout as its 0x6007 says)", ends="cable_restore"),
    FaultKind("cable_restore", "the cable is whole again: frames pass, the heartbeat goes on"),
)
_BATTERY_FAULTS = (
    FaultKind("state_of_charge", "the state of charge jumps to a value", (Argument("percent", float, range=_PERCENT),)),
    FaultKind("voltage_sag", "the pack's voltage sags by some volts", (Argument("volts", float, range=Range(0, 1000)),),
              ends="voltage_restore"),
    FaultKind("voltage_restore", "the voltage sag ends"),
)
_MODBUS_STATION_FAULTS = (
    FaultKind("exception", "requests touching a register are answered with an exception code",
              (Argument("register", str), Argument("code", int, 4, choices=_EXCEPTION_CODES)), ends="exception_end"),
    FaultKind("exception_end", "the register is served again (every register, unless one is named)",
              (Argument("register", str, None),)),
    FaultKind("silence", "the station answers nothing (on TCP its gateway answers 0x0B)", ends="silence_end"),
    FaultKind("silence_end", "the station answers again"),
)

#: Per device kind, the faults it can be given.
DEVICE_FAULTS: dict[str, dict[str, FaultKind]] = {
    "canopen drive": _kinds(
        *_NODE_FAULTS,
        FaultKind("fault", "the drive goes to FAULT and sends an EMCY with the code",
                  (Argument("code", int, 0x2310, _CODE_16),)),
        FaultKind("follow_error", "the drive stops following its target: stuck at its speed, or settling at "
                                  "target + offset_rpm when one is given",
                  (Argument("offset_rpm", float, None),), ends="follow_resume"),
        FaultKind("follow_resume", "the drive follows its target exactly again"),
        FaultKind("sto", "the drive's Safe Torque Off input opens (its e-stop chain breaks): power stage off, "
                         "FAULT with EMCY 0x8A88 as Maxon EPOS4 drives report it, no enable until released",
                  ends="sto_release"),
        FaultKind("sto_release", "the STO input closes again: a fault reset takes"),
    ),
    "canopen bms": _kinds(*_NODE_FAULTS, *_BATTERY_FAULTS),
    "modbus server": _kinds(
        FaultKind("server_down", "the server stops (connections drop, nothing answers)", ends="server_up"),
        FaultKind("server_up", "the server serves again, at the same address"),
        FaultKind("slow", "every answer comes late", (Argument("ms", float, range=Range(0, 60_000)),), ends="slow_end"),
        FaultKind("slow_end", "answers come at once again"),
        FaultKind("silence", "every answer is dropped (requests still act on the peers)", ends="silence_end"),
        FaultKind("silence_end", "answers are sent again"),
    ),
    "modbus drive": _kinds(
        FaultKind("fault", "the drive faults with the code (its fault-code register shows it; it brakes to zero)",
                  (Argument("code", int, range=Range(1, 0xFFFF)),)),
        FaultKind("stall", "the motor stops following its setpoint (a blocked motor)", ends="stall_end"),
        FaultKind("stall_end", "the motor follows again"),
        FaultKind("sto", "the drive's Safe Torque Off input opens (its e-stop chain breaks): power stage off, "
                         "tripped with fault 0x5091 as ABB ACS580 / ACS880 drives report it (or the map's "
                         "sto_fault_code), no start until released", ends="sto_release"),
        FaultKind("sto_release", "the STO input closes again: a fault reset takes"),
        *_MODBUS_STATION_FAULTS,
    ),
    "modbus servo": _kinds(
        FaultKind("fault", "the servo faults with the code (its fault-code register shows it; it brakes and holds)",
                  (Argument("code", int, range=Range(1, 0xFFFF)),)),
        FaultKind("stall", "the axis stops moving and the drive does not notice (a blocked load inside its "
                           "following-error window): in position never comes", ends="stall_end"),
        FaultKind("stall_end", "the axis moves again"),
        FaultKind("following_error", "the load blocks: the profile runs on, and once it leads the axis by more "
                                     "than the drive's following-error window the servo trips (following-error "
                                     "bit, fault 0x8611); the fault reset frees the load"),
        FaultKind("limit", "a limit switch closes where the axis stands: active while the axis is at or beyond "
                           "that point; the servo stops at once and moves only away from it",
                  (Argument("side", str, "positive", choices=("positive", "negative")),), ends="limit_end"),
        FaultKind("limit_end", "the limit switch is taken away (both, unless a side is named)",
                  (Argument("side", str, None, choices=("positive", "negative", None)),)),
        *_MODBUS_STATION_FAULTS,
    ),
    "modbus bms": _kinds(*_BATTERY_FAULTS, *_MODBUS_STATION_FAULTS),
    "serial controller": _kinds(
        FaultKind("garbage", "every answer is replaced by random bytes and a newline", ends="garbage_end"),
        FaultKind("garbage_end", "answers are clean again"),
        FaultKind("disconnect", "the port vanishes (a cable pulled out)", ends="reconnect"),
        FaultKind("reconnect", "the port is back; the controller kept its state"),
        FaultKind("error_reply", "lines starting with a text are answered with a firmware error line instead "
                                 "of being obeyed",
                  (Argument("to", str), Argument("reply", str, "invalid command format")), ends="error_reply_end"),
        FaultKind("error_reply_end", "those lines are obeyed again (all of them, unless one is named)",
                  (Argument("to", str, None),)),
        FaultKind("silence", "nothing is answered (requests are still obeyed)", ends="silence_end"),
        FaultKind("silence_end", "answers are sent again"),
    ),
    "serial axis": _kinds(
        FaultKind("axis_error", "the axis gets an error code (it brakes and goes idle until the error is cleared)",
                  (Argument("code", int, range=Range(1, 0xFFFF_FFFF)),)),
        FaultKind("stall", "the motor stops following its command (a blocked motor): its velocity is held at 0 "
                           "while the controller notices nothing (closed loop, no error)", ends="stall_end"),
        FaultKind("stall_end", "the motor follows its command again"),
    ),
}

#: Per device kind, the keys of its observed state.
DEVICE_KEYS: dict[str, tuple[str, ...]] = {
    "canopen drive": ("powered", "enabled", "cia402_state", "nmt_state", "controlword", "commanded_velocity",
                      "actual_velocity", "fault_code", "heartbeat", "silent", "following", "cable_cut", "sto"),
    "canopen bms": ("state_of_charge", "voltage", "powered", "nmt_state", "heartbeat", "silent", "cable_cut"),
    "modbus server": ("up", "silent", "delay_ms"),
    "modbus drive": ("enabled", "commanded_velocity", "actual_velocity", "controlword", "fault_code", "stall",
                     "silent", "sto"),
    "modbus servo": ("enabled", "target", "position", "target_deg", "position_deg", "in_position",
                     "following_error", "limit_positive", "limit_negative", "controlword", "fault_code", "stall",
                     "silent"),
    "modbus bms": ("state_of_charge", "voltage", "silent"),
    "serial controller": ("connected", "garbage", "silent", "requests", "error_replies"),
    "serial axis": ("enabled", "axis_state", "commanded_velocity", "actual_velocity", "error", "stall"),
}
#: Per drive kind, what its observed keys read once the cart's ``shutdown()`` left it safe:
#: ``(key, comparison, operand)``, every one must hold (a position servo has no velocity command:
#: disabled, it holds where it stands).
DRIVE_SAFE_KEYS: dict[str, tuple[tuple[str, str, Any], ...]] = {
    "canopen drive": (("enabled", "equals", False), ("commanded_velocity", "equals", 0)),
    "modbus drive": (("enabled", "equals", False), ("commanded_velocity", "equals", 0)),
    "modbus servo": (("enabled", "equals", False),),
    "serial axis": (("enabled", "equals", False), ("commanded_velocity", "equals", 0)),
}
#: What a device's velocities are in: motor rpm for every kind.
VELOCITY_UNIT = "rpm"
#: Per device kind, the units of its observed keys that have one.
DEVICE_UNITS: dict[str, dict[str, str]] = {
    "canopen drive": {"commanded_velocity": VELOCITY_UNIT, "actual_velocity": VELOCITY_UNIT},
    "canopen bms": {"state_of_charge": "%", "voltage": "V"},
    "modbus server": {"delay_ms": "ms"},
    "modbus drive": {"commanded_velocity": VELOCITY_UNIT, "actual_velocity": VELOCITY_UNIT},
    "modbus servo": {"target": "counts", "position": "counts", "target_deg": "deg", "position_deg": "deg"},
    "modbus bms": {"state_of_charge": "%", "voltage": "V"},
    "serial controller": {},
    "serial axis": {"commanded_velocity": VELOCITY_UNIT, "actual_velocity": VELOCITY_UNIT},
}
assert set(DEVICE_FAULTS) == set(DEVICE_KEYS) == set(DEVICE_UNITS) == set(BUILT_IN_DEVICE_KINDS)


def _plugin_device_kind(kind: str) -> DeviceKind:
    described = device_kind(kind)
    if described is None:
        raise KeyError(f"no device kind {kind!r} (built-in: {', '.join(BUILT_IN_DEVICE_KINDS)}; "
                       "plugin kinds: none has it)")
    return described


def device_faults(kind: str) -> dict[str, FaultKind]:
    """The faults of device kind ``kind``, built-in or a plugin simulator kind's."""
    if kind in DEVICE_FAULTS:
        return DEVICE_FAULTS[kind]
    return {fault.name: fault for fault in _plugin_device_kind(kind).faults}


def device_keys(kind: str) -> tuple[str, ...]:
    """The observed keys of device kind ``kind``, built-in or a plugin simulator kind's."""
    if kind in DEVICE_KEYS:
        return DEVICE_KEYS[kind]
    return tuple(_plugin_device_kind(kind).keys)


def device_units(kind: str) -> dict[str, str]:
    """The units of device kind ``kind``'s observed keys (those that have one)."""
    if kind in DEVICE_UNITS:
        return DEVICE_UNITS[kind]
    return dict(_plugin_device_kind(kind).units)


@dataclass(frozen=True)
class FaultCall:
    """A checked fault: the device it goes to (full name), its kind, its arguments with defaults."""

    device: str
    kind: str
    arguments: dict[str, Any]
    ends: str | None


def _canopen_devices(settings: Any, cart_config: Mapping[str, Any]) -> list[Device]:
    """A CANopen simulator's nodes, named as the cart's tables name them where one has its node id."""
    names: dict[int, list[str]] = {}
    units: dict[int, float] = {}
    for table_name, table in cart_config.items():
        if not isinstance(table, Mapping):
            continue
        node_id = table.get("node_id")
        if not isinstance(node_id, int) or isinstance(node_id, bool):
            continue
        given = table.get("name")
        names.setdefault(node_id, [])
        for name in ([given] if isinstance(given, str) and given else []) + [table_name]:
            if name not in names[node_id]:
                names[node_id].append(name)
        factor = table.get("velocity_units_per_rpm")
        if isinstance(factor, (int, float)) and not isinstance(factor, bool) and factor:
            units[node_id] = float(factor)
    devices = []
    for kind, prefix, node_ids in (("canopen drive", "drive", settings.drives), ("canopen bms", "bms", settings.bms)):
        for node_id in node_ids:
            own = names.get(node_id, [])
            plain = f"{prefix}{node_id}"
            name = own[0] if own else plain
            aliases = tuple(alias for alias in dict.fromkeys([*own[1:], plain, str(node_id)]) if alias != name)
            devices.append(Device(settings.name, name, kind, aliases,
                                  {"node_id": node_id, "velocity_units_per_rpm": units.get(node_id, 1.0)}))
    return devices


def _degrees_per_count(cart_config: Mapping[str, Any], table: str | None) -> float | None:
    """Output degrees per count from the ``units`` of cart table ``[table]``, or None."""
    units = cart_config.get(table, {}).get("units") if table else None
    if not isinstance(units, Mapping):
        return None
    from drivers.config import settings_from_mapping
    from drivers.units import DriveUnits

    try:
        per_count = settings_from_mapping(DriveUnits, units, f"{table}.units").radians_per_count
    except ConfigError:
        return None  # the cart's own check names the mistake
    return None if per_count is None else math.degrees(per_count)


def devices_of(settings: Any, cart_config: Mapping[str, Any]) -> list[Device]:
    """The devices of one simulator (its settings from ``[[bench.simulator]]``)."""
    if settings.kind == "canopen":
        return _canopen_devices(settings, cart_config)
    if settings.kind == "modbus":
        devices = [Device(settings.name, "server", "modbus server")]
        drive_id = settings.simulated_drive_id  # absent drive_id: unit 1, or no drive (a BMS alone)
        if drive_id is not None:
            devices.append(Device(settings.name, "drive", "modbus drive", (str(drive_id),),
                                  {"unit": drive_id}))
        servo_id = settings.simulated_servo_id
        if servo_id is not None:
            devices.append(Device(settings.name, "servo", "modbus servo", (str(servo_id),),
                                  {"unit": servo_id, "degrees_per_count": _degrees_per_count(
                                      cart_config, settings.servo_table)}))
        if settings.bms_id is not None:
            devices.append(Device(settings.name, "bms", "modbus bms", (str(settings.bms_id),),
                                  {"unit": settings.bms_id}))
        return devices
    if settings.kind == "serial":
        return [Device(settings.name, "controller", "serial controller"),
                Device(settings.name, "axis0", "serial axis", ("0",), {"motor": 0}),
                Device(settings.name, "axis1", "serial axis", ("1",), {"motor": 1})]
    plugin = simulator_kind(settings.kind)
    return [] if plugin is None else list(plugin.devices(settings, cart_config))


class BenchVocabulary:
    """What a bench config's simulators offer a scenario: devices, their faults, their keys."""

    def __init__(self, simulators: Sequence[Any], cart_config: Mapping[str, Any]) -> None:
        self.simulators = {settings.name: settings for settings in simulators}
        self.devices: dict[str, Device] = {}
        for settings in simulators:
            for device in devices_of(settings, cart_config):
                self.devices[device.full_name] = device

    def _of_simulator(self, simulator: str) -> list[Device]:
        return [device for device in self.devices.values() if device.simulator == simulator]

    def device(self, text: Any, where: str, key: str = "device") -> Device:
        """The device ``SIMULATOR:DEVICE`` names (aliases too); a ConfigError listing them."""
        known = ", ".join(self.devices) or "none"
        if not isinstance(text, str) or ":" not in text:
            raise ConfigError(where, key, f"expected \"SIMULATOR:DEVICE\", got {text!r} (devices: {known})")
        simulator, _, name = text.partition(":")
        return self._named(simulator, name, where, key)

    def _named(self, simulator: str, name: str, where: str, key: str) -> Device:
        if simulator not in self.simulators:
            raise ConfigError(where, key, f"no simulator {simulator!r} in the bench config "
                                          f"(simulators: {', '.join(self.simulators) or 'none'})")
        for device in self._of_simulator(simulator):
            if name == device.name or name in device.aliases:
                return device
        names = ", ".join(device.full_name for device in self._of_simulator(simulator))
        raise ConfigError(where, key, f"simulator {simulator!r} has no device {name!r} (devices: {names})")

    def check_key(self, device_text: Any, key: Any, where: str) -> tuple[str, str]:
        """(full device name, key) for an observed key; a ConfigError listing the device's keys."""
        device = self.device(device_text, where)
        keys = device_keys(device.kind)
        if key not in keys:
            raise ConfigError(where, "key", f"{device.full_name} (a {device.kind}) has no key {key!r} "
                                            f"(keys: {', '.join(keys)})")
        return device.full_name, key

    def check_fault(self, simulator: Any, device: Any, kind: Any, arguments: Mapping[str, Any], where: str) -> FaultCall:
        """A fault checked against the simulator's devices; a ConfigError naming the key at fault
        and listing what there is."""
        if not isinstance(simulator, str) or simulator not in self.simulators:
            raise ConfigError(where, "simulator", f"no simulator {simulator!r} in the bench config "
                                                  f"(simulators: {', '.join(self.simulators) or 'none'})")
        candidates = self._of_simulator(simulator)
        if device is not None:
            if not isinstance(device, (str, int)) or isinstance(device, bool):
                raise ConfigError(where, "device", f"expected a device name, got {device!r}")
            target = self._named(simulator, str(device), where, "device")
        else:
            able = [d for d in candidates if isinstance(kind, str) and kind in device_faults(d.kind)]
            if not able:
                offered = "; ".join(f"{d.full_name}: {', '.join(device_faults(d.kind))}" for d in candidates)
                raise ConfigError(where, "kind", f"no device of simulator {simulator!r} has a fault {kind!r} "
                                                 f"(faults: {offered})")
            if len(able) > 1:
                offered = ", ".join(d.full_name for d in able)
                raise ConfigError(where, "device", f"several devices of simulator {simulator!r} take fault "
                                                   f"{kind!r}: name one (devices: {offered})")
            target = able[0]
        faults = device_faults(target.kind)
        if not isinstance(kind, str) or kind not in faults:
            raise ConfigError(where, "kind", f"{target.full_name} (a {target.kind}) has no fault {kind!r} "
                                             f"(faults: {', '.join(faults)})")
        fault = faults[kind]
        checked = _check_arguments(fault, arguments, f"{where}", target)
        return FaultCall(target.full_name, kind, checked, fault.ends)

    def default_series(self) -> list[str]:
        """Device values a timeline picture shows when the scenario names none: the drives'
        commanded velocities and CiA 402 states."""
        series = [f"{device.full_name}.commanded_velocity" for device in self.devices.values()
                  if "commanded_velocity" in device_keys(device.kind) and device.detail.get("motor", 0) == 0]
        return series + [f"{device.full_name}.cia402_state" for device in self.devices.values()
                         if "cia402_state" in device_keys(device.kind)]

    def units(self) -> dict[str, str]:
        """``SIM:DEVICE.key`` -> unit, for every observed key that has one (the picture groups by it)."""
        return {f"{device.full_name}.{key}": unit for device in self.devices.values()
                for key, unit in device_units(device.kind).items()}

    def after_shutdown_checks(self) -> list[tuple[str, str, str, Any]]:
        """What a scenario checks of every simulated drive after the cart's ``shutdown()``:
        ``(device, key, comparison, operand)``: disabled, and zero commanded (see
        :data:`DRIVE_SAFE_KEYS`)."""
        return [(device.full_name, key, comparison, operand) for device in self.devices.values()
                for key, comparison, operand in DRIVE_SAFE_KEYS.get(device.kind, ())]

    def describe(self) -> str:
        """Every device with its faults and keys, as the scenario guide lists them."""
        lines = []
        for device in self.devices.values():
            aliases = f" (also {', '.join(device.aliases)})" if device.aliases else ""
            lines.append(f"{device.full_name}{aliases}: a {device.kind}")
            lines += [f"  fault {fault.describe()}" for fault in device_faults(device.kind).values()]
            lines.append(f"  keys: {', '.join(device_keys(device.kind))}")
        return "\n".join(lines)


def _check_arguments(fault: FaultKind, arguments: Mapping[str, Any], where: str, device: Device) -> dict[str, Any]:
    known = {argument.name: argument for argument in fault.arguments}
    for name in arguments:
        if name not in known:
            offered = ", ".join(argument.describe() for argument in fault.arguments) or "none"
            raise ConfigError(where, name, f"fault {fault.name} of {device.full_name} takes no argument "
                                           f"{key_text(name)} (arguments: {offered})")
    checked: dict[str, Any] = {}
    for name, argument in known.items():
        if name not in arguments:
            if argument.default is REQUIRED:
                raise ConfigError(where, name, f"fault {fault.name} needs {argument.describe()}")
            checked[name] = argument.default
            continue
        value = arguments[name]
        if argument.type is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, argument.type) or isinstance(value, bool) and argument.type is not bool:
            raise ConfigError(where, name, f"expected {argument.type.__name__}, got {value!r}")
        if argument.choices and value not in argument.choices:
            raise ConfigError(where, name, f"expected one of {', '.join(map(repr, argument.choices))}, got {value!r}")
        if argument.range is not None and not argument.range.contains(value):
            raise ConfigError(where, name, f"must be {argument.range.describe()}, got {value!r}")
        checked[name] = value
    return checked


# --- carrying faults out and observing ------------------------------------------------------------
