"""A bench config's ``[bench]`` table: the settings of each simulator kind, the bench script, the
``${NAME.KEY}`` placeholders the running simulators fill in, and the generated table of keys."""


from __future__ import annotations

import logging
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from bench.kinds import plugin_kind_names, simulator_kind
from drivers.canbus import CanBusSettings
from drivers.config import (
    KEY_TABLE_HEADER,
    VALUES_CHECKED_BY_USER,
    ConfigError,
    Range,
    setting,
    settings_from_mapping,
    settings_key_rows,
)
from ladder.errors import LadderError
from ladder.fields import short_repr

logger = logging.getLogger("ladder.bench")

_PLACEHOLDER = re.compile(r"\$\{([A-Za-z0-9_-]+)\.([A-Za-z0-9_]+)\}")
_PERCENT = Range(0, 100)
_POSITIVE = Range(0, minimum_exclusive=True)


#: A settings field with its meaning and unit, from which the plugin guide's table of ``[bench]``
#: keys is generated (:func:`bench_keys_markdown`).
_key = setting


@dataclass(frozen=True)
class CanOpenSimulatorSettings:
    """Simulated CANopen nodes (CiA 402 drives, BMSs) on one python-can bus."""

    kind: Literal["canopen"] = _key(doc="CiA 402 drives and BMSs on a python-can bus")
    name: str = _key("canopen", doc="its name in placeholders: `${NAME.interface}`, `${NAME.channel}`")
    bus: dict[str, Any] = _key(
        factory=lambda: {"interface": "virtual", "channel": "ladder-bench"},
        doc="the python-can bus, a table as the cart's `[can] bus` (`interface`, `channel`, `bitrate`, "
            "`options`). A `virtual` bus exists in one process: its nodes run in a child process "
            "(over SocketCAN `vcan0` where it is up, else a CAN hub on a private Unix socket) when the cart's bus is "
            "`${NAME.interface}` / `${NAME.channel}`, else in the cart's",
    )
    drives: list[int] = _key(factory=list, doc="node ids (1..127) of simulated CiA 402 drives; each runs "
                                               "the mode the cart writes to 0x6060")
    bms: list[int] = _key(factory=list, doc="node ids (1..127) of simulated BMSs (at least one node id in "
                                            "`drives` or `bms`)")
    bms_state_of_charge: float = _key(90.0, unit="%", doc="each BMS's charge at start")
    bms_time_scale: float = _key(1.0, doc="how many times faster than real time the packs discharge")
    drives_power_loss: Literal["coast", "brake"] = _key(
        "coast", doc="what a drive's motor does when its power goes (the `silence` fault): `coast` (it "
                     "runs down as with the power stage off) or `brake` (its holding brake stops it at once)")

    RANGES: ClassVar[dict[str, Range]] = {"bms_state_of_charge": _PERCENT, "bms_time_scale": _POSITIVE}

    def validate(self) -> None:
        if not self.drives and not self.bms:
            raise ValueError("give at least one node id in drives or bms")
        for node_id in [*self.drives, *self.bms]:
            if not 1 <= node_id <= 127:
                raise ValueError(f"node id must be 1..127, got {node_id}")

    @property
    def needs_cart_process(self) -> bool:
        """On a ``virtual`` bus: in the cart's process unless carried across (see the module)."""
        return self.bus.get("interface") == "virtual"

    def reached_by_placeholder(self, cart_config: Mapping[str, Any]) -> bool:
        """Whether the cart's tables name this simulator's bus by ``${NAME.interface}`` or
        ``${NAME.channel}`` (so it may be carried to another process)."""
        wanted = (f"${{{self.name}.interface}}", f"${{{self.name}.channel}}")
        return any(placeholder in text for text in _strings_in(cart_config) for placeholder in wanted)


@dataclass(frozen=True)
class ModbusSimulatorSettings:
    """A simulated Modbus drive and/or BMS behind one server (TCP on loopback, or RTU on a pty)."""

    kind: Literal["modbus"] = _key(doc="a Modbus drive and/or BMS behind one server, TCP on loopback or RTU on a pty")
    name: str = _key("modbus", doc="its name in placeholders: `${NAME.host}`, `${NAME.port}` (TCP), "
                                   "`${NAME.serial_port}` (RTU: the pty path the driver opens)")
    transport: Literal["tcp", "rtu"] = _key("tcp", doc="`tcp`: a server on `host`:`port`; `rtu`: a "
                                                       "pty pair at `baudrate`")
    host: str = _key("127.0.0.1", doc="the address the TCP server listens on")
    port: int = _key(0, doc="the TCP port; 0: any free port, reported as `${NAME.port}`")
    baudrate: int = _key(115200, unit="bit/s", doc="the RTU line speed")
    drive_id: int | None = _key(
        None, doc="unit id (1..247) of the simulated velocity drive. Absent: unit 1, unless the entry "
                  "gives `bms_id` or a servo and no `drive_table`, which simulates those alone",
    )
    bms_id: int | None = _key(None, doc="unit id (1..247) of the simulated BMS; absent: no BMS")
    drive_table: str | None = _key(None, doc="the cart table whose `registers` map the simulated drive "
                                             "uses; absent: the default `DriveRegisterMap`")
    bms_table: str | None = _key(None, doc="the cart table whose `registers` map the simulated BMS "
                                           "uses; absent: the default `BatteryRegisterMap`")
    servo_id: int | None = _key(None, doc="unit id (1..247) of a simulated position servo (device `servo`); "
                                          "absent: unit 3 when `servo_table` is given, else no servo")
    servo_table: str | None = _key(None, doc="the cart table whose `registers` map the simulated servo uses "
                                             "(and whose `units` its observed angles); absent: the default "
                                             "`ServoRegisterMap`")
    acceleration_rpm_s: float = _key(3000.0, unit="rpm/s", doc="the drive's ramp toward its setpoint")
    bms_state_of_charge: float = _key(90.0, unit="%", doc="the BMS's charge at start")
    bms_time_scale: float = _key(1.0, doc="how many times faster than real time the pack discharges")

    RANGES: ClassVar[dict[str, Range]] = {
        "acceleration_rpm_s": _POSITIVE, "bms_state_of_charge": _PERCENT, "bms_time_scale": _POSITIVE,
    }

    @property
    def simulated_drive_id(self) -> int | None:
        """The simulated drive's unit id, or None when this simulator holds a BMS or a servo alone."""
        if self.drive_id is not None:
            return self.drive_id
        if (self.bms_id is not None or self.simulated_servo_id is not None) and self.drive_table is None:
            return None
        return 1

    @property
    def simulated_servo_id(self) -> int | None:
        """The simulated servo's unit id, or None when this simulator holds none."""
        if self.servo_id is not None:
            return self.servo_id
        return 3 if self.servo_table is not None else None

    def validate(self) -> None:
        servo = self.simulated_servo_id
        if servo is not None and servo in (self.simulated_drive_id, self.bms_id):
            raise _setting_error("servo_id", f"the servo would share unit {servo} with the "
                                             f"{'drive' if servo == self.simulated_drive_id else 'BMS'}: "
                                             "give it a unit id of its own")
        for key in ("drive_id", "bms_id", "servo_id"):
            unit = getattr(self, key)
            if unit is not None and not 1 <= unit <= 247:
                raise _setting_error(key, f"a simulated station's unit id is 1..247, got {unit}")
        drive = self.simulated_drive_id
        if drive is not None and drive == self.bms_id:
            how = "" if self.drive_id is not None else " (unit 1 by default, as drive_table is given)"
            raise _setting_error(
                "drive_id", f"the drive{how} and the BMS would share unit {drive}: give them different "
                            "unit ids, or leave drive_id and drive_table out for a BMS alone",
            )

    needs_cart_process = False


@dataclass(frozen=True)
class SerialSimulatorSettings:
    """A simulated ODrive-style controller (two axes) on a pty pair."""

    kind: Literal["serial"] = _key(doc="an ODrive-style ASCII controller (two axes) on a pty pair")
    name: str = _key("serial", doc="its name in placeholders: `${NAME.port}`, the pty path the driver opens")
    baudrate: int = _key(115200, unit="bit/s", doc="the line speed")
    acceleration_rpm_s: float = _key(3000.0, unit="rpm/s", doc="each axis's ramp toward its command")

    RANGES: ClassVar[dict[str, Range]] = {"acceleration_rpm_s": _POSITIVE}

    needs_cart_process = False


def _setting_error(key: str, message: str) -> ValueError:
    error = ValueError(message)
    error.key = key  # type: ignore[attr-defined]  # named in the ConfigError
    return error


SIMULATOR_KINDS: dict[str, type] = {
    "canopen": CanOpenSimulatorSettings,
    "modbus": ModbusSimulatorSettings,
    "serial": SerialSimulatorSettings,
}
#: A simulator's settings: a built-in kind's, or a plugin kind's own dataclass (:mod:`bench.kinds`).
SimulatorSettings = CanOpenSimulatorSettings | ModbusSimulatorSettings | SerialSimulatorSettings | Any


def settings_type_of(kind: Any) -> type | None:
    """The settings dataclass of simulator kind ``kind``: built-in, else a plugin's; None for none."""
    if not isinstance(kind, str):
        return None
    if kind in SIMULATOR_KINDS:
        return SIMULATOR_KINDS[kind]
    plugin = simulator_kind(kind)
    return None if plugin is None else plugin.settings


def known_kinds() -> list[str]:
    """Every simulator kind a ``[[bench.simulator]]`` entry may name now."""
    return [*SIMULATOR_KINDS, *plugin_kind_names()]


@dataclass(frozen=True)
class ScriptStep:
    """Upper IO values written at ``at_s`` seconds after the loops started."""

    at_s: float = _key(unit="s", doc="when, counted from the start of the loops")
    # Checked against the cart's fields by the ladder command (a NaN is refused there, with the
    # field's own rule).
    set: dict[str, Any] = _key(doc="upper IO field = value, each checked with the field's own rules",
                               **{VALUES_CHECKED_BY_USER: True})

    RANGES: ClassVar[dict[str, Range]] = {"at_s": Range(minimum=0)}


@dataclass(frozen=True)
class _BenchTable:
    """The keys of ``[bench]``; the entries of the two lists are read each on its own."""

    simulators_in: Literal["auto", "cart", "process"] = _key(
        "auto", doc="where the simulators run: `cart` (the cart's process), `process` or `auto` (one "
                    "child process; nodes on a `virtual` CAN bus too when the cart reaches it by "
                    "placeholders, else in the cart's process)")
    simulator: list[dict[str, Any]] = _key(factory=list, doc="one `[[bench.simulator]]` entry per "
                                                             "simulator, chosen by `kind` (rows below)")
    script: list[dict[str, Any]] = _key(factory=list, doc="`[[bench.script]]` entries: upper IO "
                                                          "writes at given times (rows below)")


@dataclass(frozen=True)
class BenchSettings:
    """A parsed ``[bench]`` table."""

    simulators_in: str
    simulators: tuple[SimulatorSettings, ...]
    script: tuple[ScriptStep, ...]


def read_bench_settings(
    table: Mapping[str, Any] | None, source: str, cart_config: Mapping[str, Any] | None = None
) -> BenchSettings:
    """Parse a ``[bench]`` table; errors name ``source``, the entry and the key.

    Given the cart's tables, a simulator's ``drive_table`` / ``bms_table`` must name one of them.
    """
    if table is not None and not isinstance(table, Mapping):
        raise ConfigError(f"{source}: bench", None, f"expected a table, got {short_repr(table)}")
    table = dict(table or {})
    # Each [[bench.simulator]] and [[bench.script]] entry is read below by its own settings
    # (their checks, their messages), so the lists are taken out before the table's own check.
    entries: dict[str, Any] = {name: table.pop(name, []) for name in ("simulator", "script")}
    raw = settings_from_mapping(_BenchTable, table, f"{source}: bench")
    for name, value in entries.items():
        if not isinstance(value, list):
            raise ConfigError(f"{source}: bench", name,
                              f"expected an array of tables ([[bench.{name}]]), got {short_repr(value)}")
    simulators = []
    for index, entry in enumerate(entries["simulator"]):
        where = f"{source}: bench.simulator[{index}]"
        if not isinstance(entry, Mapping):
            raise ConfigError(where, None, f"expected a table, got {short_repr(entry)}")
        kind = entry.get("kind")
        try:
            settings_type = settings_type_of(kind)
        except LadderError as error:  # a plugin kind's entry point that does not load
            raise ConfigError(where, "kind", str(error)) from None
        if settings_type is None:
            raise ConfigError(where, "kind", f"unknown simulator {short_repr(kind)} "
                                             f"(known: {', '.join(known_kinds())})")
        simulator = settings_from_mapping(settings_type, entry, where)
        if isinstance(simulator, CanOpenSimulatorSettings):
            CanBusSettings.from_mapping(simulator.bus, f"{where}.bus")
        for key in ("drive_table", "bms_table", "servo_table"):
            named = getattr(simulator, key, None)
            if cart_config is not None and named is not None and not isinstance(cart_config.get(named), Mapping):
                raise ConfigError(where, key, f"names cart table [{named}], which the config does not have")
        simulators.append(simulator)
    names = [simulator.name for simulator in simulators]
    for name in names:
        if names.count(name) > 1:
            raise ConfigError(f"{source}: bench.simulator", "name", f"two simulators are named {name!r}")
    script = tuple(
        settings_from_mapping(ScriptStep, step, f"{source}: bench.script[{index}]")
        for index, step in enumerate(entries["script"])
    )
    return BenchSettings(raw.simulators_in, tuple(simulators), tuple(sorted(script, key=lambda s: s.at_s)))


def expected_values(settings: BenchSettings) -> dict[str, dict[str, Any]]:
    """Stand-ins for what the simulators will report, to check a bench config without them."""
    values: dict[str, dict[str, Any]] = {}
    for simulator in settings.simulators:
        if isinstance(simulator, CanOpenSimulatorSettings):
            values[simulator.name] = {"interface": simulator.bus.get("interface"),
                                      "channel": simulator.bus.get("channel")}
        elif isinstance(simulator, ModbusSimulatorSettings):
            if simulator.transport == "tcp":
                values[simulator.name] = {"host": simulator.host, "port": simulator.port or 1502}
            else:
                values[simulator.name] = {"serial_port": f"/tmp/ladder-bench/{simulator.name}-driver"}
        elif isinstance(simulator, SerialSimulatorSettings):
            values[simulator.name] = {"port": f"/tmp/ladder-bench/{simulator.name}-driver"}
        else:
            plugin = simulator_kind(simulator.kind)
            values[simulator.name] = dict(plugin.placeholder_values(simulator)) if plugin is not None else {}
    return values


def substitute(
    value: Any, values: Mapping[str, Mapping[str, Any]], where: str = "config", path: tuple[str, ...] = ()
) -> Any:
    """``value`` with every ``${NAME.KEY}`` replaced from ``values`` (tables and lists too).

    ``where`` names the file; ``path`` is where ``value`` sits in it (keys, ``[index]`` on
    list items). An unknown placeholder is a :class:`ConfigError` ``FILE: TABLE: KEY: message``.
    """
    if isinstance(value, Mapping):
        return {key: substitute(item, values, where, (*path, str(key))) for key, item in value.items()}
    if isinstance(value, list):
        return [substitute(item, values, where, (*path[:-1], f"{path[-1] if path else ''}[{index}]"))
                for index, item in enumerate(value)]
    if not isinstance(value, str) or "${" not in value:
        return value

    def lookup(match: re.Match[str]) -> Any:
        name, key = match.groups()
        if name not in values or key not in values[name]:
            known = ", ".join(f"${{{n}.{k}}}" for n, keys in values.items() for k in keys) or "none"
            table = ".".join(path[:-1])
            raise ConfigError(f"{where}: {table}" if table else where, path[-1] if path else None,
                              f"{match.group(0)} names no simulator value (known: {known})")
        return values[name][key]

    whole = _PLACEHOLDER.fullmatch(value)
    if whole:
        return lookup(whole)
    return _PLACEHOLDER.sub(lambda match: str(lookup(match)), value)


def _strings_in(value: Any) -> list[str]:
    """Every string inside a config value (tables and lists walked)."""
    if isinstance(value, str):
        return [value]
    if isinstance(value, Mapping):
        return [text for item in value.values() for text in _strings_in(item)]
    if isinstance(value, list):
        return [text for item in value for text in _strings_in(item)]
    return []


# --- the documentation of the keys --------------------------------------------------------------


def _simulated_devices() -> list[str]:
    """How each simulated device behaves, read off the simulators themselves."""
    import inspect

    import canopen

    from drivers.canopen.settings import DRIVE_EDS, packaged_eds
    from drivers.canopen.sim import SimulatedBms, SimulatedCia402Drive
    from drivers.modbus.position_sim import ServoDynamics
    from drivers.modbus.sim import DriveDynamics, SimulatedBattery

    drive = {name: parameter.default
             for name, parameter in inspect.signature(SimulatedCia402Drive.__init__).parameters.items()}
    dictionary = canopen.import_od(packaged_eds(DRIVE_EDS), 1)

    def eds_default(index: int) -> Any:
        return dictionary[index].default

    canopen_pack = SimulatedBms(1)
    modbus_pack = SimulatedBattery()
    dynamics = DriveDynamics()
    servo = ServoDynamics()
    curve = ", ".join(f"{percent:g} % {volts:g} V" for percent, volts in modbus_pack.OPEN_CIRCUIT_CURVE)
    return [
        f"- **CiA 402 drive** (`canopen`, `drives`), with the packaged EDS `{DRIVE_EDS}`. Units are "
        "the drive's own: with the driver's default `velocity_units_per_rpm = 1` velocity is in rpm "
        "and position in motor revolutions (a position unit is a velocity unit times a minute). "
        f"Profile velocity (0x6060 = 3 or 9): the speed follows 0x60FF with a time constant of "
        f"{drive['time_constant_s']:g} s within profile acceleration 0x6083 = {eds_default(0x6083)} "
        f"and deceleration 0x6084 = {eds_default(0x6084)} rpm/s; target reached within "
        f"{drive['target_window']} rpm. Profile position (1): a move to the set-point at up to "
        f"profile velocity 0x6081 = {eds_default(0x6081)} rpm ({eds_default(0x6081) / 60:g} "
        "position units per second) within the same acceleration limits; position actual 0x6064 "
        f"is whole units; target reached within {drive['position_window']} unit. Profile torque "
        "(4): torque actual 0x6077 is the command (per mille); the speed settles at "
        f"{drive['rpm_per_per_mille']:g} rpm per per mille with a time constant of "
        f"{drive['load_time_constant_s']:g} s. Quick stop brakes at 0x6085 = {eds_default(0x6085)} rpm/s.",
        f"- **CANopen BMS** (`canopen`, `bms`): {canopen_pack.cells} cells, "
        f"{canopen_pack.capacity_ah:g} Ah, a constant load of {canopen_pack.load_current_a:g} A. "
        "Discharge by coulomb counting: the charge falls by load × elapsed time × "
        f"`bms_time_scale`, so {100 * canopen_pack.load_current_a / canopen_pack.capacity_ah:g} % "
        "an hour at `bms_time_scale = 1`. Open-circuit voltage linear in the state of charge, from "
        f"{canopen_pack.empty_cell_v:g} V a cell empty to {canopen_pack.full_cell_v:g} V full; the "
        f"voltage reported is that less load × internal resistance ({canopen_pack.internal_resistance_ohm:g} "
        f"Ω). Temperature rises from {canopen_pack.ambient_c:g} °C with the I²R heating (time "
        "constant 10 min, also scaled).",
        f"- **Modbus drive** (`modbus`): the speed ramps toward the setpoint at `acceleration_rpm_s` "
        f"(disabled, it coasts down at that rate; quick stop brakes at {dynamics.quick_stop_rpm_s:g} "
        f"rpm/s); a setpoint beyond {dynamics.max_rpm:g} rpm is refused with exception 0x03; no write "
        f"for {dynamics.watchdog_s:g} s while enabled faults it (code 0x7500, as real VFDs do).",
        f"- **Modbus servo** (`modbus`, `servo_id` / `servo_table`): a position servo that follows its "
        f"target on a trapezoidal profile (the profile registers where the map has them, else "
        f"{servo.profile_velocity_counts_s:g} counts/s and {servo.profile_acceleration_counts_s2:g} counts/s²); "
        f"in position within {servo.position_window:g} counts of the target once the profile is done; "
        f"quick stop brakes at {servo.quick_stop_counts_s2:g} counts/s²; disabled or faulted it holds where it "
        f"stands (never drifts back to 0); a following error trips it once the profile leads the axis by "
        f"{servo.following_error_window:g} counts (fault 0x8611); no write for {servo.watchdog_s:g} s while "
        f"enabled faults it (0x7500); a profile velocity above {servo.max_velocity_counts_s:g} counts/s is "
        "refused with exception 0x03.",
        f"- **Modbus BMS** (`modbus`): {modbus_pack.cells} cells, {modbus_pack.capacity_ah:g} Ah, a "
        f"constant load of {modbus_pack.load_a:g} A. Coulomb counting between accesses, scaled by "
        f"`bms_time_scale`: {100 * modbus_pack.load_a / modbus_pack.capacity_ah:g} % an hour at 1. "
        f"Open-circuit voltage per cell piecewise linear in the state of charge ({curve}); the "
        f"voltage reported is that less load × internal resistance "
        f"({modbus_pack.internal_resistance_ohm:g} Ω). Temperature rises from 25 °C with the I²R "
        "heating (time constant about 10 min).",
        "- **Serial controller** (`serial`): two axes of an ODrive-style ASCII controller; each "
        "axis's speed ramps toward its command at `acceleration_rpm_s` in closed loop.",
    ]


def bench_keys_markdown() -> str:
    """Every ``[bench]`` key of every simulator kind in one table, and what each simulated device
    does, as the plugin guide shows them (Markdown).

    Generated from the settings classes above (fields, types, defaults, ``RANGES``, the ``doc``
    and ``unit`` metadata) and the simulators' own parameters, so the guide cannot drift from
    the code: a test compares the two. ``python -m bench keys`` prints it.
    """
    lines = list(KEY_TABLE_HEADER)
    lines += settings_key_rows("`[bench]`", _BenchTable)
    for kind, settings_type in SIMULATOR_KINDS.items():
        lines += settings_key_rows(f"`[[bench.simulator]]` {kind}", settings_type)
    lines += settings_key_rows("`[[bench.script]]`", ScriptStep)
    lines += ["", "What the simulated devices do:", "", *_simulated_devices()]
    return "\n".join(lines) + "\n"
