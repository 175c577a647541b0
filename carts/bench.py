"""The simulated peers a bench run starts, read from a config's ``[bench]`` table.

A bench config is a cart's deployment config pointed at simulated drives, plus a ``[bench]``
table saying which simulators to start and, optionally, a script of upper IO writes::

    [bench]
    simulators_in = "auto"        # "cart" (this process), "process" (one child process), "auto"

    [[bench.simulator]]
    kind = "canopen"              # CiA 402 drives and BMSs on a python-can bus
    bus = { interface = "virtual", channel = "diff-drive-bench" }
    drives = [1, 2]
    bms = [10]

    [[bench.simulator]]
    kind = "modbus"               # a Modbus drive and/or BMS, TCP on loopback or RTU on a pty
    name = "vfd"                  # its values are ${vfd.port} (TCP) or ${vfd.serial_port} (RTU)
    drive_table = "traction"      # the cart table whose [traction.registers] map the drive uses

    [[bench.simulator]]
    kind = "serial"               # an ODrive-style ASCII controller on a pty pair
    name = "odrive"               # its value is ${odrive.port}: the path the driver opens

    [[bench.script]]
    at_s = 1.0                    # seconds after the loops started
    set = { linear_velocity_cmd = 0.5 }

Every key of every kind, with its type, default, range and unit, and what each simulated device
does (the batteries' discharge model among it) is in one table in ``docs/plugin-guide.md``,
generated from the settings classes below by :func:`bench_keys_markdown`
(``python -m carts.bench keys``); a test keeps the guide equal to it. A ``modbus`` entry with
``bms_id`` and no ``drive_id`` / ``drive_table`` simulates a BMS alone.

Strings of the form ``${NAME.KEY}`` anywhere in the cart's tables are replaced with what the
simulators report once started (a whole-string placeholder takes the value's own type, so
``port = "${vfd.port}"`` becomes an integer).

``auto`` runs the simulators in a child process (Modbus, serial, CAN on SocketCAN or
udp_multicast), so their Python work does not compete with the cart's loops for the GIL. A
``virtual`` CAN bus exists inside one process only; its nodes go to the child process too when
the cart reaches their bus through the placeholders (``bus = { interface = "${can.interface}",
channel = "${can.channel}" }``), over a bus that crosses processes:

- SocketCAN ``vcan0`` where this machine has it up (the simulator's bus becomes ``socketcan`` /
  ``vcan0``);
- elsewhere (a laptop: no kernel CAN, no root) the virtual channel inside the child process,
  served to the cart by a :class:`~drivers.canbus.CanBusHub` on 127.0.0.1 (python-can-remote):
  the placeholders become ``remote`` / ``ws://127.0.0.1:PORT/``.

A cart whose tables name the ``virtual`` bus themselves keeps the nodes in its process, and so
does ``simulators_in = "cart"`` (for stepping and debugging both sides in one process; the
placeholders are then the virtual bus). ``python -m carts.bench peers --config FILE`` (or
``--spec JSON``, as the bench
starts it) runs them in a process of their own; with ``--trace`` it prints one
``event`` line per change of a simulated drive's enable state or command (used by the tests to
watch a cart from the drive's side).

Scenarios (``ladder.scenario``) inject faults and observe devices through :class:`BenchPeers`
(``inject``, ``start_sampling``, ``take_samples``, ``observe``; the vocabulary is in
:mod:`carts.bench_faults`): direct calls for simulators in the cart's process; for those in the
child process, ``--control`` makes its stdin a JSON-lines channel (``{"id": 1, "command":
"inject", ...}``, ``"sample"``, ``"observe"``), answered on stdout with ``{"id": 1, "ok": true,
"time": ...}`` or ``{"id": 1, "error": ...}`` and followed by ``{"sample": t, "devices": {...}}``
lines while sampling; the end of stdin stops it.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import logging
import os
import re
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar, Literal

from drivers.base import DriverError
from drivers.canbus import CanBusSettings
from drivers.config import (
    KEY_TABLE_HEADER,
    VALUES_CHECKED_BY_USER,
    ConfigError,
    Range,
    settings_from_mapping,
    setting,
    settings_key_rows,
)
from carts.bench_faults import (
    BenchVocabulary,
    CanOpenControl,
    ModbusControl,
    SerialControl,
    SimulatorControl,
    devices_of,
)
from ladder.configfile import read_toml
from ladder.errors import LadderError
from ladder.fields import short_repr

logger = logging.getLogger("ladder.carts.bench")

READY_TIMEOUT_S = 20.0
#: How long a command to the child process (a fault) may take to be answered.
CONTROL_TIMEOUT_S = 10.0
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
            "(over SocketCAN `vcan0` where it is up, else a hub on 127.0.0.1) when the cart's bus is "
            "`${NAME.interface}` / `${NAME.channel}`, else in the cart's",
    )
    drives: list[int] = _key(factory=list, doc="node ids (1..127) of simulated CiA 402 drives; each runs "
                                               "the mode the cart writes to 0x6060")
    bms: list[int] = _key(factory=list, doc="node ids (1..127) of simulated BMSs (at least one node id in "
                                            "`drives` or `bms`)")
    bms_state_of_charge: float = _key(90.0, unit="%", doc="each BMS's charge at start")
    bms_time_scale: float = _key(1.0, doc="how many times faster than real time the packs discharge")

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
                  "gives `bms_id` and no `drive_table`, which simulates a BMS alone",
    )
    bms_id: int | None = _key(None, doc="unit id (1..247) of the simulated BMS; absent: no BMS")
    drive_table: str | None = _key(None, doc="the cart table whose `registers` map the simulated drive "
                                             "uses; absent: the default `DriveRegisterMap`")
    bms_table: str | None = _key(None, doc="the cart table whose `registers` map the simulated BMS "
                                           "uses; absent: the default `BatteryRegisterMap`")
    acceleration_rpm_s: float = _key(3000.0, unit="rpm/s", doc="the drive's ramp toward its setpoint")
    bms_state_of_charge: float = _key(90.0, unit="%", doc="the BMS's charge at start")
    bms_time_scale: float = _key(1.0, doc="how many times faster than real time the pack discharges")

    RANGES: ClassVar[dict[str, Range]] = {
        "acceleration_rpm_s": _POSITIVE, "bms_state_of_charge": _PERCENT, "bms_time_scale": _POSITIVE,
    }

    @property
    def simulated_drive_id(self) -> int | None:
        """The simulated drive's unit id, or None when this simulator holds a BMS alone."""
        if self.drive_id is not None:
            return self.drive_id
        if self.bms_id is not None and self.drive_table is None:
            return None
        return 1

    def validate(self) -> None:
        for key in ("drive_id", "bms_id"):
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
SimulatorSettings = CanOpenSimulatorSettings | ModbusSimulatorSettings | SerialSimulatorSettings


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
        settings_type = SIMULATOR_KINDS.get(kind) if isinstance(kind, str) else None
        if settings_type is None:
            raise ConfigError(where, "kind", f"unknown simulator {short_repr(kind)} "
                                             f"(known: {', '.join(SIMULATOR_KINDS)})")
        simulator = settings_from_mapping(settings_type, entry, where)
        if isinstance(simulator, CanOpenSimulatorSettings):
            CanBusSettings.from_mapping(simulator.bus, f"{where}.bus")
        for key in ("drive_table", "bms_table"):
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
        else:
            values[simulator.name] = {"port": f"/tmp/ladder-bench/{simulator.name}-driver"}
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


#: The SocketCAN channel a virtual bench bus moves to when this machine has it up.
VCAN_CHANNEL = "vcan0"


def cross_process_can_bus() -> dict[str, Any] | None:
    """The SocketCAN bus a virtual bench bus moves to (``vcan0`` when up), or None: a hub then."""
    from drivers.canbus import kernel_has_socketcan, network_interface_is_up

    if kernel_has_socketcan() and network_interface_is_up(VCAN_CHANNEL):
        return {"interface": "socketcan", "channel": VCAN_CHANNEL}
    return None


# --- the simulators themselves -----------------------------------------------------------------


class _Started:
    """One running simulator: what the cart needs to reach it, how to stop it, how to watch it."""

    def __init__(self, name: str, values: dict[str, Any], stop: Any, watch: Any = None,
                 control: SimulatorControl | None = None) -> None:
        self.name = name
        self.values = values
        self.stop = stop
        self.watch = watch  # () -> {drive name: (enabled, command)} for tracing
        self.on_change: Any = None  # set by the tracer: called with watch()'s values on a write
        self.control = control  # faults and observation (carts.bench_faults)


def _start_canopen(settings: CanOpenSimulatorSettings, workdir: str, cart_config: Mapping[str, Any],
                   hub_host: str | None = None) -> _Started:
    """``hub_host``: serve the (virtual) bus to other processes from that loopback address."""
    from drivers.canbus import CanBusHub, open_can_bus
    from drivers.canopen.sim import SimulatedBms, SimulatedCia402Drive, Simulation

    bus = CanBusSettings.from_mapping(settings.bus, f"simulator {settings.name}: bus")
    reached = bus
    hub = None
    if hub_host is not None:
        hub = CanBusHub(bus.channel, host=hub_host).start()
        reached = hub.client_settings
    try:
        simulation = Simulation(open_can_bus(bus)).start()
    except BaseException:
        if hub is not None:
            hub.stop()
        raise
    drives = []
    try:
        for node_id in settings.drives:
            drives.append(simulation.add(SimulatedCia402Drive(node_id)))
        for node_id in settings.bms:
            simulation.add(SimulatedBms(node_id, state_of_charge=settings.bms_state_of_charge,
                                        time_scale=settings.bms_time_scale))
    except BaseException:
        simulation.stop()
        if hub is not None:
            hub.stop()
        raise

    def stop() -> None:
        simulation.stop()
        if hub is not None:
            hub.stop()

    def watch() -> dict[str, tuple[bool, float]]:
        return {
            f"{settings.name}:drive{drive.node_id}": (
                drive.cia402_state.name == "OPERATION_ENABLED", float(drive.target_velocity))
            for drive in drives
        }

    control = CanOpenControl(devices_of(settings, cart_config), simulation)
    return _Started(settings.name, {"channel": reached.channel, "interface": reached.interface}, stop, watch,
                    control)


def _register_map(cart_config: Mapping[str, Any], table: str | None, map_type: type, where: str) -> Any:
    if table is None:
        return None
    from drivers.modbus.registers import register_map_from_config

    return register_map_from_config(cart_config, table, map_type, where)


def _start_modbus(settings: ModbusSimulatorSettings, workdir: str, cart_config: Mapping[str, Any]) -> _Started:
    from drivers.modbus.registers import BatteryRegisterMap, DriveRegisterMap
    from drivers.modbus.sim import DriveDynamics, SimulatedBattery, SimulatedDrive, SimulatedModbusServer

    where = f"simulator {settings.name}"
    peers: list[Any] = []
    drive = None
    if settings.simulated_drive_id is not None:
        drive = SimulatedDrive(
            registers=_register_map(cart_config, settings.drive_table, DriveRegisterMap, where),
            dynamics=DriveDynamics(acceleration_rpm_s=settings.acceleration_rpm_s),
            device_id=settings.simulated_drive_id,
        )
        peers.append(drive)
    if settings.bms_id is not None:
        peers.append(SimulatedBattery(
            registers=_register_map(cart_config, settings.bms_table, BatteryRegisterMap, where),
            device_id=settings.bms_id, state_of_charge=settings.bms_state_of_charge,
            time_scale=settings.bms_time_scale,
        ))
    pair = None
    if settings.transport == "tcp":
        server = SimulatedModbusServer(peers, tcp=(settings.host, settings.port)).start()
        values: dict[str, Any] = {"host": settings.host, "port": server.port}
        address = (settings.host, server.port)

        def make_server() -> Any:  # server_up: the same peers at the same address
            return SimulatedModbusServer(peers, tcp=address).start()
    else:
        from drivers.serial.ptypair import PtyPair

        pair = PtyPair(workdir, settings.name).start()
        server = SimulatedModbusServer(peers, rtu_port=pair.device_end, baudrate=settings.baudrate).start()
        values = {"serial_port": pair.driver_end}

        def make_server() -> Any:
            return SimulatedModbusServer(peers, rtu_port=pair.device_end, baudrate=settings.baudrate).start()

    named_peers = {name: peer for name, peer in zip(
        [name for name, given in (("drive", settings.simulated_drive_id), ("bms", settings.bms_id)) if given is not None], peers)}
    control = ModbusControl(devices_of(settings, cart_config), server, named_peers, make_server)

    def stop() -> None:
        control.stop()  # the server running now (a server_up fault may have replaced the first)
        if pair is not None:
            pair.stop()

    def watch() -> dict[str, tuple[bool, float]]:
        if drive is None:
            return {}
        return {f"{settings.name}:drive": (drive.enabled, float(drive.setpoint_rpm))}

    started = _Started(settings.name, values, stop, watch, control)
    if drive is not None:
        # Writes are seen where they land, not at the tracer's next poll: a cart's last write
        # before it exits must be timed before that exit.
        original_on_write = drive.on_write

        def on_write(words: dict[str, list[int]]) -> Any:
            result = original_on_write(words)
            if started.on_change is not None:
                started.on_change(watch())
            return result

        drive.on_write = on_write  # type: ignore[method-assign]
    return started


def _start_serial(settings: SerialSimulatorSettings, workdir: str, cart_config: Mapping[str, Any]) -> _Started:
    from drivers.serial.ptypair import PtyPair
    from drivers.serial.protocol import AXIS_CLOSED_LOOP
    from drivers.serial.sim import SimulatedSerialDrive

    pair = PtyPair(workdir, settings.name).start()
    try:
        simulator = SimulatedSerialDrive(pair.device_end, settings.baudrate, settings.acceleration_rpm_s).start()
    except BaseException:
        pair.stop()
        raise

    control = SerialControl(devices_of(settings, cart_config), simulator, pair)

    def watch() -> dict[str, tuple[bool, float]]:
        with simulator.lock:
            return {
                f"{settings.name}:axis{motor}": (
                    simulator.axis_state[motor] == AXIS_CLOSED_LOOP,
                    round(simulator.command_turns_s[motor] * 60.0, 3),  # rpm
                )
                for motor in (0, 1)
            }

    return _Started(settings.name, {"port": pair.driver_end}, control.stop, watch, control)


_STARTERS = {"canopen": _start_canopen, "modbus": _start_modbus, "serial": _start_serial}


def _start_all(simulators: Sequence[SimulatorSettings], workdir: str, cart_config: Mapping[str, Any],
               hubs: Mapping[str, str] | None = None) -> list[_Started]:
    """Start each simulator; ``hubs``: CANopen simulator name -> the loopback address its bus is
    served on to other processes."""
    started: list[_Started] = []
    try:
        for simulator in simulators:
            if isinstance(simulator, CanOpenSimulatorSettings) and hubs and simulator.name in hubs:
                started.append(_start_canopen(simulator, workdir, cart_config, hubs[simulator.name]))
            else:
                started.append(_STARTERS[simulator.kind](simulator, workdir, cart_config))  # type: ignore[arg-type]
    except BaseException:
        for running in reversed(started):
            running.stop()
        raise
    return started


class BenchPeers:
    """The simulators of one bench run, in this process or a child process."""

    def __init__(self, settings: BenchSettings, cart_config: Mapping[str, Any], source: str) -> None:
        self.settings = settings
        self.cart_config = dict(cart_config)
        self.source = source
        self.values: dict[str, dict[str, Any]] = {}
        self.where: dict[str, str] = {}  # simulator name -> "cart process" / "child process <pid>"
        self._workdir = tempfile.TemporaryDirectory(prefix="ladder-bench-")
        self._local: list[_Started] = []
        self._child: subprocess.Popen[str] | None = None
        self._controls: dict[str, SimulatorControl] = {}  # simulators in this process, by name
        self._remote: set[str] = set()  # simulators in the child process
        self._child_lock = threading.Lock()  # one command at a time on the child's stdin
        self._replies: dict[int, tuple[threading.Event, list[dict[str, Any]]]] = {}
        self._next_request = 0
        self._child_samples: collections.deque[tuple[float, dict[str, dict[str, Any]]]] = collections.deque(
            maxlen=100_000)
        self._latest_child_sample: dict[str, dict[str, Any]] = {}
        self._hubs: dict[str, str] = {}  # CANopen simulator name -> where its virtual bus is served

    def _place(self) -> tuple[list[SimulatorSettings], list[SimulatorSettings]]:
        """The simulators for this process and those for the child, as they will run there."""
        mode = self.settings.simulators_in
        local: list[SimulatorSettings] = []
        remote: list[SimulatorSettings] = []
        for simulator in self.settings.simulators:
            if mode == "cart":
                local.append(simulator)
            elif not simulator.needs_cart_process:
                remote.append(simulator)
            elif isinstance(simulator, CanOpenSimulatorSettings) and simulator.reached_by_placeholder(self.cart_config):
                vcan = cross_process_can_bus()
                if vcan is not None:
                    remote.append(dataclasses.replace(simulator, bus=vcan))
                    logger.info("simulator %s: its virtual bus runs on SocketCAN %s", simulator.name,
                                vcan["channel"])
                else:
                    remote.append(simulator)
                    self._hubs[simulator.name] = "127.0.0.1"
            else:
                level = logging.WARNING if mode == "process" else logging.INFO
                logger.log(
                    level,
                    "simulator %s runs in the cart's process: the cart names its bus %s:%s itself "
                    "(${%s.interface} / ${%s.channel} would let it run in a process of its own)",
                    simulator.name, simulator.bus.get("interface"), simulator.bus.get("channel"),
                    simulator.name, simulator.name,
                )
                local.append(simulator)
        return local, remote

    def start(self) -> BenchPeers:
        """Start every simulator; returns once all of them are serving."""
        local, remote = self._place()
        try:
            if remote:
                self._start_child(remote)
            self._local = _start_all(local, self._workdir.name, self.cart_config)
        except BaseException:
            self.stop()
            raise
        for started in self._local:
            self.values[started.name] = started.values
            self.where[started.name] = "cart process"
            if started.control is not None:
                self._controls[started.name] = started.control
        return self

    def _start_child(self, simulators: Sequence[SimulatorSettings]) -> None:
        spec = json.dumps({
            "simulators": [asdict(simulator) for simulator in simulators],
            "workdir": self._workdir.name,
            "cart_config": self.cart_config,
            "hubs": self._hubs,
        })
        child = subprocess.Popen(
            [sys.executable, "-m", "carts.bench", "peers", "--spec", spec, "--control"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self._child = child
        assert child.stdout is not None
        deadline = time.monotonic() + READY_TIMEOUT_S
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DriverError(f"bench simulators did not get ready within {READY_TIMEOUT_S:.0f} s")
            readable, _, _ = select.select([child.stdout], [], [], remaining)
            if not readable:
                continue
            line = child.stdout.readline()
            if not line:
                raise DriverError(
                    f"bench simulators exited with code {child.wait()} before getting ready "
                    "(their error is above)"
                )
            if line.startswith("ready "):
                self.values.update(json.loads(line[len("ready "):]))
                break
        for simulator in simulators:
            self.where[simulator.name] = f"child process {child.pid}"
            if simulator.name in self._hubs:
                served = self.values.get(simulator.name, {}).get("channel")
                self.where[simulator.name] += f" (its virtual CAN bus served at {served})"
            self._remote.add(simulator.name)
        threading.Thread(target=self._drain, args=(child,), name="bench-peers-output", daemon=True).start()

    def _drain(self, child: subprocess.Popen[str]) -> None:
        """Read the child's output: replies to commands, device samples, other lines (logged)."""
        assert child.stdout is not None
        for line in child.stdout:
            message = _control_message(line)
            if message is None:
                logger.debug("simulators: %s", line.rstrip())
            elif "sample" in message:
                self._latest_child_sample = message["devices"]
                self._child_samples.append((float(message["sample"]), message["devices"]))
            elif "id" in message:
                waiting = self._replies.get(message["id"])
                if waiting is not None:
                    waiting[1].append(message)
                    waiting[0].set()
        for event, _ in list(self._replies.values()):
            event.set()  # the child is gone: nobody will answer

    def _ask_child(self, command: dict[str, Any], timeout_s: float = CONTROL_TIMEOUT_S) -> dict[str, Any]:
        child = self._child
        if child is None or child.stdin is None or child.poll() is not None:
            raise DriverError("the bench simulators' process is not running")
        with self._child_lock:
            self._next_request += 1
            request = self._next_request
            waiting: tuple[threading.Event, list[dict[str, Any]]] = (threading.Event(), [])
            self._replies[request] = waiting
            try:
                child.stdin.write(json.dumps({"id": request, **command}) + "\n")
                child.stdin.flush()
            except (BrokenPipeError, OSError) as error:
                self._replies.pop(request, None)
                raise DriverError(f"the bench simulators' process does not take commands: {error}") from None
        try:
            if not waiting[0].wait(timeout_s) or not waiting[1]:
                raise DriverError(f"the bench simulators' process did not answer {command.get('command')!r} "
                                  f"within {timeout_s:g} s")
        finally:
            self._replies.pop(request, None)
        reply = waiting[1][0]
        if "error" in reply:
            raise DriverError(f"bench simulators: {reply['error']}")
        return reply

    @property
    def child_pid(self) -> int | None:
        """The process id of the simulators' child process, None when none runs."""
        child = self._child
        return child.pid if child is not None and child.poll() is None else None

    @property
    def vocabulary(self) -> BenchVocabulary:
        """The devices, faults and observable keys of this bench's simulators."""
        return BenchVocabulary(self.settings.simulators, self.cart_config)

    def inject(self, simulator: str, device: str | None, kind: str, **arguments: Any) -> float:
        """Inject fault ``kind`` into ``device`` of ``simulator`` (see :mod:`carts.bench_faults`),
        wherever the simulator runs; returns the ``time.monotonic()`` at which it took effect.

        A fault the simulator does not offer, or bad arguments, raise a ConfigError (a ValueError)
        naming the key and listing what there is; a simulator that cannot do it, a DriverError.
        """
        call = self.vocabulary.check_fault(simulator, device, kind, arguments, f"fault {kind!r}")
        device_name = call.device.partition(":")[2]
        if simulator in self._controls:
            self._controls[simulator].inject(device_name, call.kind, call.arguments)
            return time.monotonic()
        reply = self._ask_child({"command": "inject", "simulator": simulator, "device": device_name,
                                 "kind": call.kind, "arguments": call.arguments})
        return float(reply["time"])

    def start_sampling(self, interval_s: float) -> None:
        """Have the child process send every device's state each ``interval_s`` (0 stops it);
        simulators in this process are read when :meth:`take_samples` is called."""
        if self._remote:
            self._ask_child({"command": "sample", "interval_s": interval_s})

    def take_samples(self) -> list[tuple[float, dict[str, dict[str, Any]]]]:
        """Device states since the last call, as ``(time.monotonic(), {device: state})``: one
        reading of the simulators in this process now, and the child's samples received since."""
        samples = []
        while self._child_samples:
            samples.append(self._child_samples.popleft())
        if self._controls:
            now = time.monotonic()
            devices: dict[str, dict[str, Any]] = {}
            for control in self._controls.values():
                devices.update(control.observe())
            samples.append((now, devices))
        return samples

    def observe(self) -> dict[str, dict[str, Any]]:
        """Every simulated device's state: read now in this process, the latest sample from the
        child (when sampling, else asked for now)."""
        devices: dict[str, dict[str, Any]] = {}
        if self._remote:
            devices.update(self._latest_child_sample or self._ask_child({"command": "observe"})["devices"])
        for control in self._controls.values():
            devices.update(control.observe())
        return devices

    def substitute(self, cart_config: Mapping[str, Any]) -> dict[str, Any]:
        """The cart's config with the simulators' ``${NAME.KEY}`` values filled in."""
        return substitute(dict(cart_config), self.values, self.source)

    def stop(self) -> None:
        """Stop every simulator; idempotent."""
        for started in reversed(self._local):
            try:
                started.stop()
            except Exception:  # noqa: BLE001 - stop the others too
                logger.exception("stopping simulator %s", started.name)
        self._local = []
        child, self._child = self._child, None
        if child is not None:
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)
                try:
                    child.wait(5.0)
                except subprocess.TimeoutExpired:
                    child.kill()
                    child.wait(5.0)
            if child.stdin is not None:
                child.stdin.close()
        self._workdir.cleanup()

    def __enter__(self) -> BenchPeers:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()


def start_bench(table: Mapping[str, Any], cart_config: Mapping[str, Any], source: str) -> tuple[BenchPeers, BenchSettings]:
    """Parse ``[bench]`` and start its simulators (the ``ladder bench`` entry point)."""
    settings = read_bench_settings(table, source, cart_config)
    return BenchPeers(settings, cart_config, source).start(), settings


# --- the documentation of the keys --------------------------------------------------------------


def _simulated_devices() -> list[str]:
    """How each simulated device behaves, read off the simulators themselves."""
    import inspect

    import canopen

    from drivers.canopen.settings import DRIVE_EDS, packaged_eds
    from drivers.canopen.sim import SimulatedBms, SimulatedCia402Drive
    from drivers.modbus.sim import DriveDynamics, SimulatedBattery

    drive = {name: parameter.default
             for name, parameter in inspect.signature(SimulatedCia402Drive.__init__).parameters.items()}
    dictionary = canopen.import_od(packaged_eds(DRIVE_EDS), 1)

    def eds_default(index: int) -> Any:
        return dictionary[index].default

    canopen_pack = SimulatedBms(1)
    modbus_pack = SimulatedBattery()
    dynamics = DriveDynamics()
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
    the code: a test compares the two. ``python -m carts.bench keys`` prints it.
    """
    lines = list(KEY_TABLE_HEADER)
    lines += settings_key_rows("`[bench]`", _BenchTable)
    for kind, settings_type in SIMULATOR_KINDS.items():
        lines += settings_key_rows(f"`[[bench.simulator]]` {kind}", settings_type)
    lines += settings_key_rows("`[[bench.script]]`", ScriptStep)
    lines += ["", "What the simulated devices do:", "", *_simulated_devices()]
    return "\n".join(lines) + "\n"


# --- the child process ---------------------------------------------------------------------------


class _Tracer:
    """Prints ``event <monotonic s> <drive> enabled=<0|1> command=<rpm>`` once per change."""

    def __init__(self, started: Sequence[_Started]) -> None:
        self.started = started
        self.last: dict[str, tuple[bool, float]] = {}
        self.lock = threading.Lock()
        for running in started:
            running.on_change = self.report

    def report(self, values: Mapping[str, tuple[bool, float]]) -> None:
        now = time.monotonic()
        with self.lock:
            for name, value in values.items():
                if self.last.get(name) != value:
                    self.last[name] = value
                    print(f"event {now:.6f} {name} enabled={int(value[0])} command={value[1]:g}", flush=True)

    def run(self, stop: threading.Event) -> None:
        while not stop.wait(0.002):
            for running in self.started:
                if running.watch is not None:
                    self.report(running.watch())


def _control_message(line: str) -> dict[str, Any] | None:
    """A JSON-lines control message from the child (a reply or a sample), or None for other output."""
    if not line.startswith("{"):
        return None
    try:
        message = json.loads(line)
    except ValueError:
        return None
    return message if isinstance(message, dict) else None


class _ControlChannel:
    """The child's side of the control channel: JSON commands on stdin, replies and device
    samples as JSON lines on stdout (``time.monotonic()`` is system-wide, so the parent compares
    the times with its own)."""

    def __init__(self, started: Sequence[_Started], done: threading.Event) -> None:
        self.controls = {running.name: running.control for running in started if running.control is not None}
        self.done = done
        self.output_lock = threading.Lock()
        self.interval_s = 0.0
        self.interval_changed = threading.Event()

    def send(self, message: Mapping[str, Any]) -> None:
        text = json.dumps(message, default=str)
        with self.output_lock:
            print(text, flush=True)

    def observe(self) -> dict[str, dict[str, Any]]:
        devices: dict[str, dict[str, Any]] = {}
        for control in self.controls.values():
            devices.update(control.observe())
        return devices

    def answer(self, command: Mapping[str, Any]) -> dict[str, Any]:
        verb = command.get("command")
        if verb == "inject":
            control = self.controls.get(command.get("simulator"))
            if control is None:
                raise ValueError(f"no simulator {command.get('simulator')!r} in this process "
                                 f"(simulators: {', '.join(self.controls)})")
            control.inject(command["device"], command["kind"], command.get("arguments") or {})
            return {"time": time.monotonic()}
        if verb == "sample":
            self.interval_s = float(command.get("interval_s") or 0.0)
            self.interval_changed.set()
            return {}
        if verb == "observe":
            return {"time": time.monotonic(), "devices": self.observe()}
        raise ValueError(f"unknown command {verb!r} (commands: inject, sample, observe)")

    def read_commands(self) -> None:
        for line in sys.stdin:
            if not line.strip():
                continue
            request = None
            try:
                command = json.loads(line)
                request = command.get("id")
                reply = self.answer(command)
                self.send({"id": request, "ok": True, **reply})
            except Exception as error:  # noqa: BLE001 - told to the parent, the simulators run on
                self.send({"id": request, "error": f"{type(error).__name__}: {error}"})
        self.done.set()  # end of stdin: the parent closed it or died

    def run_sampler(self) -> None:
        while not self.done.is_set():
            interval = self.interval_s
            if interval <= 0:
                self.interval_changed.wait(0.5)
                self.interval_changed.clear()
                continue
            next_at = time.monotonic()
            while not self.done.is_set() and self.interval_s == interval:
                now = time.monotonic()
                try:
                    self.send({"sample": now, "devices": self.observe()})
                except Exception:  # noqa: BLE001 - keep sampling
                    logger.exception("sampling the simulators")
                next_at += interval
                if self.done.wait(max(0.0, next_at - time.monotonic())):
                    return
                if next_at < time.monotonic() - interval:
                    next_at = time.monotonic()  # fell behind (a loaded machine): no burst to catch up


def _parse_spec_simulator(entry: Mapping[str, Any]) -> SimulatorSettings:
    return settings_from_mapping(SIMULATOR_KINDS[entry["kind"]], entry, "simulator spec")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m carts.bench peers (--spec JSON | --config FILE) [--trace] [--control]``: run
    simulators until SIGTERM or the end of stdin. ``python -m carts.bench keys``: print the
    table of ``[bench]`` keys."""
    parser = argparse.ArgumentParser(prog="python -m carts.bench", description="bench simulators in a process")
    commands = parser.add_subparsers(dest="command", required=True)
    peers = commands.add_parser("peers", help="run simulators from a JSON spec (made by BenchPeers)")
    given = peers.add_mutually_exclusive_group(required=True)
    given.add_argument("--spec", help="JSON: simulators, workdir, cart_config (made by BenchPeers)")
    given.add_argument("--config", help="a bench config: start every simulator its [bench] names")
    peers.add_argument("--trace", action="store_true", help="print an event line per drive change")
    peers.add_argument("--until-stdin-closes", action="store_true",
                       help="also stop when stdin reaches its end (the parent closed it or died)")
    peers.add_argument("--control", action="store_true",
                       help="take JSON-line commands on stdin (inject a fault, sample the devices) and "
                            "answer on stdout; stop at the end of stdin")
    commands.add_parser("keys", help="print the table of [bench] keys (Markdown), as the plugin guide has it")
    arguments = parser.parse_args(argv)
    if arguments.command == "keys":
        print(bench_keys_markdown(), end="")
        return 0
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="simulators %(name)s: %(message)s")
    if arguments.config:
        try:
            config = read_toml(arguments.config)
            bench = read_bench_settings(config.get("bench"), arguments.config)
        except (LadderError, ConfigError) as error:
            print(f"simulators: {error}", file=sys.stderr, flush=True)
            return 2
        spec = {"simulators": [asdict(s) for s in bench.simulators], "cart_config": config}
    else:
        spec = json.loads(arguments.spec)
    simulators = [_parse_spec_simulator(entry) for entry in spec["simulators"]]
    done = threading.Event()
    for signal_number in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signal_number, lambda *_: done.set())
    workdir = spec.get("workdir") or tempfile.mkdtemp(prefix="ladder-peers-")
    try:
        started = _start_all(simulators, workdir, spec.get("cart_config", {}), spec.get("hubs"))
    except (DriverError, OSError, RuntimeError, TimeoutError) as error:
        print(f"simulators: could not start: {error}", file=sys.stderr, flush=True)
        return 1
    print("ready " + json.dumps({s.name: s.values for s in started}), flush=True)
    tracer = None
    if arguments.trace:
        tracer = threading.Thread(target=_Tracer(started).run, args=(done,), name="trace", daemon=True)
        tracer.start()

    def parent_gone() -> None:
        sys.stdin.read()  # returns at EOF: the parent closed our stdin or died
        done.set()

    if arguments.control:
        channel = _ControlChannel(started, done)
        threading.Thread(target=channel.read_commands, name="control", daemon=True).start()
        threading.Thread(target=channel.run_sampler, name="sampler", daemon=True).start()
    elif arguments.until_stdin_closes:
        threading.Thread(target=parent_gone, name="stdin-watch", daemon=True).start()
    done.wait()
    if tracer is not None:
        tracer.join(1.0)
    for running in reversed(started):
        running.stop()
    print("stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
