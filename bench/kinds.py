"""Simulator kinds: what a ``[[bench.simulator]]`` entry's ``kind`` names, the built-in ones
(``canopen``, ``modbus``, ``serial``) and a plugin's own.

A plugin gives a kind of its own as a :class:`SimulatorKind`: the settings dataclass its
``[[bench.simulator]]`` entries are read into, the function that starts one, the devices it
holds, each device kind's faults and observed keys (with their units), and the ``${NAME.KEY}``
values ``ladder check`` stands in for the running simulator's. It is found in either of two ways:

- the entry point group ``ladder.bench_simulators`` of an installed package (name = the kind,
  value = ``module:attribute``, the :class:`SimulatorKind`), read when a bench config names
  the kind; such a kind may run in the bench's child process (``separate_process=True``),
  which finds it the same way;
- :func:`register_simulator_kind` from Python (a test module, a script starting the bench
  itself): known in this process only, so the simulator runs in the cart's process.

The vocabulary types a kind is made of (:class:`Argument`, :class:`FaultKind`,
:class:`Device`, :class:`DeviceKind`) and what a started simulator hands back
(:class:`StartedSimulator`) are here too; :mod:`bench.faults` and :mod:`bench.peers` use them
for the built-in kinds as well.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from drivers.config import Range
from ladder.plugins import PluginError, registered

logger = logging.getLogger("ladder.bench")

#: The entry point group of simulator kinds from installed packages.
SIMULATOR_KIND_GROUP = "ladder.bench_simulators"
#: The kinds this package brings (their settings in :mod:`bench.config`).
BUILT_IN_KINDS = ("canopen", "modbus", "serial")
#: The device kinds their simulators hold (their faults and keys in :mod:`bench.faults`).
BUILT_IN_DEVICE_KINDS = ("canopen drive", "canopen bms", "modbus server", "modbus drive", "modbus servo",
                         "modbus bms", "serial controller", "serial axis")

REQUIRED: Any = object()


@dataclass(frozen=True)
class Argument:
    """One argument of a fault: its type, default (or required), allowed values."""

    name: str
    type: type
    default: Any = REQUIRED
    range: Range | None = None
    choices: tuple[Any, ...] = ()
    help: str = ""

    def describe(self) -> str:
        text = f"{self.name} ({self.type.__name__}"
        if self.default is not REQUIRED:
            text += f", default {self.default!r}"
        if self.choices:
            text += f", one of {', '.join(map(repr, self.choices))}"
        elif self.range is not None:
            text += f", {self.range.describe()}"
        return text + ")"


@dataclass(frozen=True)
class FaultKind:
    """A fault a device kind can be given; ``ends`` names the fault that undoes it."""

    name: str
    help: str
    arguments: tuple[Argument, ...] = ()
    ends: str | None = None

    def describe(self) -> str:
        arguments = f" ({', '.join(argument.describe() for argument in self.arguments)})" if self.arguments else ""
        ends = f"; ended by {self.ends}" if self.ends else ""
        return f"{self.name}{arguments}: {self.help}{ends}"


@dataclass(frozen=True)
class Device:
    """One simulated device: ``simulator:name``, its kind, other names it answers to."""

    simulator: str
    name: str
    kind: str
    aliases: tuple[str, ...] = ()
    detail: dict[str, Any] = field(default_factory=dict)  # node_id, units, ...

    @property
    def full_name(self) -> str:
        return f"{self.simulator}:{self.name}"


@dataclass(frozen=True)
class DeviceKind:
    """What a scenario can do to a device of one kind (``faults``) and read of it (``keys``,
    each key's unit in ``units`` where it has one: the timeline picture groups by it)."""

    faults: tuple[FaultKind, ...] = ()
    keys: tuple[str, ...] = ()
    units: Mapping[str, str] = field(default_factory=dict)


class StartedSimulator:
    """One running simulator: what the cart needs to reach it (``values``: the ``${NAME.KEY}``
    placeholders' values), how to stop it, how to watch it.

    ``control``: the object faults go to and devices are read from (a
    :class:`bench.control.SimulatorControl`: ``inject(device, kind, arguments)``, ``observe()``,
    ``stop()``); ``watch``: ``() -> {drive name: (enabled, command)}`` for ``--trace``, or None.
    """

    def __init__(self, name: str, values: dict[str, Any], stop: Callable[[], None], watch: Any = None,
                 control: Any = None) -> None:
        self.name = name
        self.values = values
        self.stop = stop
        self.watch = watch
        self.on_change: Any = None  # set by the tracer: called with watch()'s values on a write
        self.control = control


@dataclass(frozen=True)
class SimulatorKind:
    """A simulator kind of a plugin's own.

    - ``settings``: a frozen dataclass with a ``kind`` and a ``name`` field; a
      ``[[bench.simulator]]`` entry is read into it with the built-in kinds' rules (unknown keys,
      wrong types and a ``RANGES`` class attribute's ranges are errors naming file, entry, key).
    - ``start(settings, workdir, cart_config) -> StartedSimulator``: start one, serving when it
      returns (``workdir``: a private folder removed after the run).
    - ``devices(settings, cart_config) -> [Device]``: the devices it holds, each of a kind in
      ``device_kinds``.
    - ``device_kinds``: device kind -> :class:`DeviceKind` (its faults, keys, units).
    - ``placeholder_values(settings) -> {KEY: value}``: stand-ins for the running simulator's
      ``values``, so ``ladder check`` can fill ``${NAME.KEY}`` without starting it.
    - ``separate_process``: it may run in the bench's child process (only a kind from the
      entry point group: the child process finds it there); else it runs in the cart's.
    """

    settings: type
    start: Callable[[Any, str, Mapping[str, Any]], StartedSimulator]
    devices: Callable[[Any, Mapping[str, Any]], Sequence[Device]]
    device_kinds: Mapping[str, DeviceKind]
    placeholder_values: Callable[[Any], dict[str, Any]] = lambda _settings: {}
    separate_process: bool = False
    description: str = ""


_registered: dict[str, SimulatorKind] = {}
_loaded: dict[tuple[str, str], SimulatorKind] = {}  # (name, entry point value) -> loaded kind
_lock = threading.Lock()


def check_simulator_kind(name: str, kind: Any) -> SimulatorKind:
    """``kind`` checked as simulator kind ``name``; a :class:`PluginError` saying what is wrong."""
    what = f"simulator kind {name!r}"
    if not isinstance(name, str) or not name.isidentifier():
        raise PluginError(f"simulator kind {name!r}: a kind's name is an identifier (letters, digits, _)")
    if name in BUILT_IN_KINDS:
        raise PluginError(f"{what}: a built-in kind has that name (built-in: {', '.join(BUILT_IN_KINDS)})")
    if not isinstance(kind, SimulatorKind):
        raise PluginError(f"{what}: expected a bench.kinds.SimulatorKind, got {type(kind).__name__}")
    if not dataclasses.is_dataclass(kind.settings) or not isinstance(kind.settings, type):
        raise PluginError(f"{what}: settings must be a dataclass, got {kind.settings!r}")
    names = {item.name for item in dataclasses.fields(kind.settings)}
    for needed in ("kind", "name"):
        if needed not in names:
            raise PluginError(f"{what}: settings {kind.settings.__name__} has no field {needed!r} "
                              "(every simulator's settings have kind and name)")
    for device_kind, described in kind.device_kinds.items():
        if device_kind in BUILT_IN_DEVICE_KINDS:
            raise PluginError(f"{what}: device kind {device_kind!r} is a built-in one: name yours otherwise")
        if not isinstance(described, DeviceKind):
            raise PluginError(f"{what}: device kind {device_kind!r}: expected a DeviceKind, "
                              f"got {type(described).__name__}")
        faults = {fault.name for fault in described.faults}
        for fault in described.faults:
            if fault.ends is not None and fault.ends not in faults:
                raise PluginError(f"{what}: device kind {device_kind!r}: fault {fault.name!r} ends with "
                                  f"{fault.ends!r}, which is not one of its faults ({', '.join(sorted(faults))})")
        unknown_units = sorted(set(described.units) - set(described.keys))
        if unknown_units:
            raise PluginError(f"{what}: device kind {device_kind!r}: units for {unknown_units[0]!r}, which is "
                              f"not one of its keys ({', '.join(described.keys) or 'none'})")
    return kind


def register_simulator_kind(name: str, kind: SimulatorKind) -> None:
    """Make ``[[bench.simulator]] kind = name`` start ``kind`` in this process (see the module)."""
    check_simulator_kind(name, kind)
    with _lock:
        _registered[name] = kind
    logger.debug("simulator kind %s registered", name)


def unregister_simulator_kind(name: str) -> None:
    """Forget a kind :func:`register_simulator_kind` made known (no error when it was not)."""
    with _lock:
        _registered.pop(name, None)


def registered_by_entry_point(name: str) -> bool:
    """Whether kind ``name`` comes from the ``ladder.bench_simulators`` entry point group."""
    return name not in _registered and name in registered(SIMULATOR_KIND_GROUP)


def simulator_kind(name: str) -> SimulatorKind | None:
    """The plugin kind ``name``: registered from Python, else from an entry point; None when
    neither has it. A broken entry point is a :class:`PluginError` naming it."""
    with _lock:
        if name in _registered:
            return _registered[name]
    entry = registered(SIMULATOR_KIND_GROUP).get(name)
    if entry is None:
        return None
    with _lock:
        cached = _loaded.get((name, entry.value))
    if cached is not None:
        return cached
    try:
        loaded = entry.load()
    except (Exception, SystemExit) as error:
        raise PluginError(f"simulator kind {name!r}: loading entry point {entry.value!r} of group "
                          f"{SIMULATOR_KIND_GROUP!r} raised {type(error).__name__}: {error}") from error
    kind = check_simulator_kind(name, loaded)
    with _lock:
        _loaded[(name, entry.value)] = kind
    return kind


def plugin_kind_names() -> list[str]:
    """Every plugin kind known now: registered from Python and from entry points."""
    with _lock:
        names = set(_registered)
    return sorted(names | set(registered(SIMULATOR_KIND_GROUP)))


def device_kind(name: str) -> DeviceKind | None:
    """The plugin device kind ``name`` among the known plugin simulator kinds, or None."""
    for kind_name in plugin_kind_names():
        kind = simulator_kind(kind_name)
        if kind is not None and name in kind.device_kinds:
            return kind.device_kinds[name]
    return None
