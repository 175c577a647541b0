"""A scenario file: what to run, what to do when, and what must hold; read and checked whole.

A scenario is a TOML file (by convention ``NAME.scenario.toml``)::

    [scenario]
    name = "left wheel heartbeat lost while driving"
    cart = "diff_drive"                          # short name, module:Class or path.py:Class
    config = "../configs/diff_drive.bench.toml"  # relative to this file (default: the cart's bench config)
    duration_s = 6
    seed = 7                                     # optional: draws of randomised steps (else one is chosen)
    plot = ["linear_velocity", "can:left.commanded_velocity"]   # optional: the picture's series

    [config]                                     # optional: laid over the config, table by table
    cart = { low_battery_delay_ms = 500 }

    [[step]]
    at_s = 1.0                                   # or { between = [4, 6] }: drawn with the seed
    set = { linear_velocity_cmd = 0.5 }          # upper_io writes, checked with the field's rules

    [[step]]
    at_s = 3.0
    fault = { simulator = "can", device = "left", kind = "heartbeat_stop", for_s = 1.0 }
    expect = [                                   # one table or a list of them
        { device = "can:right", key = "commanded_velocity", equals = 0, within_s = 0.7 },
        { toast = "drive lost", within_s = 0.7 },
    ]

Everything is checked when the file is loaded, before anything starts: an error is a
:class:`ScenarioError` naming the file, the step and the key (``FILE: step 2: fault.kind: ...``).
Faults and devices are checked against the bench config's simulators by the bench plugin
(``ladder.bench`` entry point ``peers``), so ``ladder`` itself knows nothing of buses.

Expectations (see :mod:`ladder.scenario.expectations` for how each is judged):

- ``field = NAME`` / ``device = "SIM:DEVICE", key = KEY``: compared with ``equals`` (numbers
  within ``tolerance``), ``not_equals``, ``at_least``, ``at_most``, ``above``, ``below``,
  ``matches`` (a regular expression, for text); ``equals = "unknown"`` holds while the value is
  unknown (None: a lower IO field whose device is lost), ``not_equals = "unknown"`` while it is
  known (a text that reads "unknown" is matched with ``matches``); ``within_s = W`` (holds at some time within W
  seconds of the step), ``throughout_s = D`` (holds all through D seconds from the step) or
  ``until_s = T`` (all through, up to T seconds after the loops started); ``after_s`` moves the
  window's start later than the step.
- ``toast = PATTERN`` (a toast matching the regular expression within ``within_s``; default the
  rest of the run), ``no_toast = PATTERN`` (none from the step on for ``throughout_s``; default
  the rest of the run), with an optional ``level``.
- ``loop = NAME`` (or ``"*"``, every loop) with statistics at the end of the run: ``restarts``,
  ``errors``, ``overruns``, ``skipped``, ``stalls``, ``ticks``, ``lateness_p99_ms``, ... each a
  number (equal to it) or a table of comparisons (``{ at_most = 5 }``).
"""

from __future__ import annotations

import copy
import math
import random
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ladder.cart import discover_loops
from ladder.configfile import key_text, read_toml
from ladder.errors import FieldValueError, LadderError
from ladder.fields import FieldKind, fields_of, short_repr

#: Suffix of the files the pytest plugin collects.
SCENARIO_SUFFIX = ".scenario.toml"
DEFAULT_SAMPLE_MS = 20.0
#: Bounds a scenario file is read within (a longer run, more steps or a bigger file is a mistake).
MAX_DURATION_S = 24 * 3600.0
MIN_SAMPLE_MS, MAX_SAMPLE_MS = 1.0, 10_000.0
MAX_STEPS = 10_000
MAX_SCENARIO_BYTES = 1024 * 1024
SCENARIO_KEYS = ("name", "cart", "config", "duration_s", "seed", "plot", "sample_ms", "description")
STEP_KEYS = ("at_s", "name", "set", "fault", "expect")
FAULT_KEYS = ("simulator", "device", "kind", "for_s")
COMPARISONS = ("equals", "not_equals", "at_least", "at_most", "above", "below", "matches")
#: The operand of ``equals`` / ``not_equals`` that stands for an unknown value (None in Python,
#: null in JSON): TOML has no null.
UNKNOWN = "unknown"


class _Unknown:
    """The operand :data:`UNKNOWN` once read: equal to None only."""

    def __repr__(self) -> str:
        return UNKNOWN


UNKNOWN_VALUE = _Unknown()
TIMING_KEYS = ("within_s", "throughout_s", "until_s", "after_s")
#: Loop statistics an expectation may name: the LoopStats counters, and ``<distribution>_<stat>``.
LOOP_COUNTERS = ("ticks", "overruns", "skipped", "restarts", "errors", "stalls", "state")
LOOP_DISTRIBUTIONS = ("lateness", "duration")
LOOP_DISTRIBUTION_STATS = ("p50_ms", "p95_ms", "p99_ms", "max_ms", "mean_ms")
LOOP_KEYS = LOOP_COUNTERS + tuple(
    f"{distribution}_{stat}" for distribution in LOOP_DISTRIBUTIONS for stat in LOOP_DISTRIBUTION_STATS
)


class ScenarioError(LadderError):
    """A scenario file that cannot be run; the message names the file, the step and the key."""


@dataclass(frozen=True)
class Comparison:
    """One condition on a value: ``operator`` (one of :data:`COMPARISONS`) and its operand."""

    operator: str
    operand: Any
    tolerance: float = 0.0

    def holds(self, value: Any) -> bool:
        """Whether ``value`` meets the condition (a value of another type never does)."""
        operand = self.operand
        if self.operator == "matches":
            return isinstance(value, str) and re.search(operand, value) is not None
        numeric = _is_number(value) and _is_number(operand)
        if self.operator in ("equals", "not_equals"):
            if operand is UNKNOWN_VALUE:
                equal = value is None
            elif numeric:
                equal = abs(float(value) - float(operand)) <= self.tolerance
            else:
                equal = type(value) is type(operand) and value == operand
            return equal if self.operator == "equals" else not equal
        if not numeric:
            return False
        value, operand = float(value), float(operand)
        return {
            "at_least": value >= operand, "at_most": value <= operand,
            "above": value > operand, "below": value < operand,
        }[self.operator]

    def describe(self) -> str:
        symbol = {"equals": "==", "not_equals": "!=", "at_least": ">=", "at_most": "<=", "above": ">",
                  "below": "<", "matches": "matches"}[self.operator]
        text = f"{symbol} {_shown(self.operand)}"
        if self.tolerance and self.operator in ("equals", "not_equals"):
            text += f" ± {_shown(self.tolerance)}"
        return text


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _shown(value: Any) -> str:
    if value is UNKNOWN_VALUE:
        return UNKNOWN
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, str):
        return repr(value)
    return str(value)


@dataclass(frozen=True)
class Expectation:
    """What must hold, checked on the run's timeline after the run.

    ``subject`` is "field", "device", "toast", "no_toast" or "loop"; ``series`` the timeline series
    it reads (a field name, ``SIM:DEVICE.key``) or the toast pattern or loop name; ``mode`` is
    "within", "throughout" or "at_end" (loop statistics). The window starts ``after_s`` after the
    step's time and lasts ``span_s`` (None: to the end of the run), or ends at ``until_s``.
    """

    step: int  # 1-based step number
    number: int  # 1-based within the step
    subject: str
    series: str
    mode: str
    comparisons: tuple[Comparison, ...] = ()
    after_s: float = 0.0
    span_s: float | None = None
    until_s: float | None = None
    level: str | None = None
    loop_checks: tuple[tuple[str, Comparison], ...] = ()
    label: str = ""

    def window(self, anchor_s: float, duration_s: float) -> tuple[float, float]:
        """The expectation's window in seconds since the loops started, for a step at ``anchor_s``."""
        if self.mode == "at_end":
            return duration_s, duration_s
        start = anchor_s + self.after_s
        if self.until_s is not None:
            return start, self.until_s
        return start, duration_s if self.span_s is None else start + self.span_s

    def describe(self) -> str:
        """The expectation in a line: what is compared, how, and when."""
        if self.label:
            return self.label
        if self.subject == "loop":
            checks = ", ".join(f"{key} {comparison.describe()}" for key, comparison in self.loop_checks)
            return f"loop {self.series}: {checks} at the end"
        if self.subject in ("toast", "no_toast"):
            what = f"{'a' if self.subject == 'toast' else 'no'} toast matching {self.series!r}"
            if self.level:
                what += f" at level {self.level}"
        else:
            what = f"{self.series} " + " and ".join(comparison.describe() for comparison in self.comparisons)
        if self.mode == "throughout":
            if self.until_s is not None:
                when = f"throughout, until {self.until_s:g} s"
            elif self.span_s is None:
                when = "throughout, to the end of the run"
            else:
                when = f"throughout {self.span_s:g} s"
        elif self.span_s is None:
            when = "before the end of the run"
        else:
            when = f"within {self.span_s:g} s"
        if self.after_s:
            when += f", from {self.after_s:g} s after the step"
        return f"{what} {when}"


@dataclass(frozen=True)
class Fault:
    """A checked fault: simulator, device (full name ``SIM:DEVICE``), kind, arguments; ``for_s``
    injects ``ends`` (the fault that undoes it) that long after."""

    simulator: str
    device: str
    kind: str
    arguments: dict[str, Any]
    for_s: float | None = None
    ends: str | None = None

    def describe(self) -> str:
        arguments = "".join(f" {name}={_shown(value)}" for name, value in self.arguments.items() if value is not None)
        duration = f" for {self.for_s:g} s (then {self.ends})" if self.for_s is not None else ""
        return f"fault {self.device} {self.kind}{arguments}{duration}"


@dataclass(frozen=True)
class Step:
    """One step: at ``at_s`` seconds after the loops started, writes, a fault and expectations."""

    number: int  # 1-based, in file order
    at_s: float
    set: dict[str, Any] = field(default_factory=dict)
    fault: Fault | None = None
    expect: tuple[Expectation, ...] = ()
    name: str = ""
    drawn: bool = False  # at_s was drawn with the seed

    def describe_actions(self) -> str:
        parts = []
        if self.set:
            parts.append("set " + ", ".join(f"{name} = {value!r}" for name, value in self.set.items()))
        if self.fault is not None:
            parts.append(self.fault.describe())
        return "; ".join(parts)


@dataclass
class Scenario:
    """A loaded, checked scenario: ready to run with :func:`ladder.scenario.run_scenario`."""

    path: Path | None
    name: str
    cart_target: str | type
    config_path: str | None
    duration_s: float
    seed: int
    steps: list[Step]
    plot: list[str] = field(default_factory=list)
    sample_ms: float = DEFAULT_SAMPLE_MS
    description: str = ""
    config_patch: dict[str, Any] = field(default_factory=dict)
    randomised: bool = False  # some value was drawn with the seed
    # Resolved while loading, used by the runner:
    cart_class: type | None = None
    run: Any = None  # ladder.session.CartRun
    bench_settings: Any = None
    vocabulary: Any = None

    @property
    def source(self) -> str:
        return str(self.path) if self.path is not None else self.name

    @property
    def expectations(self) -> list[Expectation]:
        return [expectation for step in self.steps for expectation in step.expect]


def merge_config(config: Mapping[str, Any] | None, patch: Mapping[str, Any]) -> dict[str, Any]:
    """``config`` with ``patch`` laid over it: tables merged key by key, other values replaced."""
    merged = copy.deepcopy(dict(config or {}))
    for key, value in patch.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = merge_config(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


class _Reader:
    """Reads one scenario file, naming the file, the step and the key in every error."""

    def __init__(self, source: str, rng: random.Random) -> None:
        self.source = source
        self.rng = rng
        self.drew = False

    def error(self, where: str, message: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {where}: {message}" if where else f"{self.source}: {message}")

    def table(self, value: Any, where: str) -> dict[str, Any]:
        if not isinstance(value, Mapping):
            raise self.error(where, f"expected a table, got {short_repr(value)}")
        return dict(value)

    def only_keys(self, table: Mapping[str, Any], allowed: tuple[str, ...], where: str) -> None:
        for key in table:
            if key not in allowed:
                raise self.error(f"{where}.{key_text(key)}" if where else key_text(key),
                                 f"unknown key (known: {', '.join(allowed)})")

    def number(self, value: Any, where: str, minimum: float | None = 0.0, positive: bool = False,
               drawable: bool = False, maximum: float | None = None) -> float:
        """A finite number within the bounds; a drawn one (``between``, ``choice``) is checked
        as drawn, and its error says it was drawn."""
        if drawable and isinstance(value, Mapping):
            drawn = self.draw(value, where)
            try:
                return self.number(drawn, where, minimum, positive, maximum=maximum)
            except ScenarioError as error:
                raise ScenarioError(f"{error} (drawn from {short_repr(dict(value))})") from None
        if not _is_number(value) or not math.isfinite(float(value)):
            raise self.error(where, f"expected a number, got {short_repr(value)}")
        value = float(value)
        if positive and value <= 0:
            raise self.error(where, f"must be above 0, got {value:g}")
        if minimum is not None and value < minimum:
            raise self.error(where, f"must be at least {minimum:g}, got {value:g}")
        if maximum is not None and value > maximum:
            raise self.error(where, f"must be at most {maximum:g}, got {value:g}")
        return value

    def draw(self, spec: Mapping[str, Any], where: str) -> Any:
        """``{ between = [a, b] }`` (uniform; integers when both ends are) or ``{ choice = [...] }``."""
        if set(spec) == {"between"}:
            bounds = spec["between"]
            if (not isinstance(bounds, list) or len(bounds) != 2
                    or not all(_is_number(b) and math.isfinite(b) for b in bounds) or bounds[0] > bounds[1]):
                raise self.error(f"{where}.between", f"expected [low, high] with low <= high, got {short_repr(bounds)}")
            self.drew = True
            if all(isinstance(b, int) for b in bounds):
                return self.rng.randint(bounds[0], bounds[1])
            return round(self.rng.uniform(float(bounds[0]), float(bounds[1])), 6)
        if set(spec) == {"choice"}:
            options = spec["choice"]
            if not isinstance(options, list) or not options:
                raise self.error(f"{where}.choice", f"expected a non-empty list, got {short_repr(options)}")
            self.drew = True
            return self.rng.choice(options)
        raise self.error(where, f"expected a value, {{ between = [low, high] }} or {{ choice = [...] }}, "
                                f"got {short_repr(dict(spec))}")


def load_scenario(
    path: str | Path,
    *,
    cart: str | type | None = None,
    seed: int | None = None,
) -> Scenario:
    """Read and check the scenario at ``path``; ``cart`` runs another cart than the file names
    (e.g. a deliberately broken one), ``seed`` overrides the file's seed.

    Raises :class:`ScenarioError` naming the file, step and key of the first problem.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError:
        size = 0  # read_toml says what is wrong with the path
    if size > MAX_SCENARIO_BYTES:
        raise ScenarioError(f"{path}: {size} bytes: a scenario file is at most {MAX_SCENARIO_BYTES} bytes")
    try:
        raw = read_toml(str(path))
    except LadderError as error:
        raise ScenarioError(str(error)) from None
    try:
        return scenario_from_mapping(raw, path, cart=cart, seed=seed)
    except RecursionError:
        raise ScenarioError(f"{path}: its tables nest too deep to be read") from None


def scenario_from_mapping(
    raw: Mapping[str, Any],
    path: Path | None,
    *,
    cart: str | type | None = None,
    seed: int | None = None,
) -> Scenario:
    """A scenario from a parsed file (``path`` names it and anchors its relative paths)."""
    source = str(path) if path is not None else "scenario"
    probe = _Reader(source, random.Random(0))
    probe.only_keys(raw, ("scenario", "config", "step"), "")
    if "scenario" not in raw:
        raise probe.error("", "no [scenario] table (it needs at least name, cart and duration_s)")
    head = probe.table(raw["scenario"], "scenario")
    patch = probe.table(raw.get("config", {}), "config")
    probe.only_keys(head, SCENARIO_KEYS, "scenario")
    given_seed = head.get("seed")
    if given_seed is not None and (not isinstance(given_seed, int) or isinstance(given_seed, bool)):
        raise probe.error("scenario.seed", f"expected an integer, got {short_repr(given_seed)}")
    if seed is None:
        seed = given_seed if given_seed is not None else random.SystemRandom().randrange(2**32)
    reader = _Reader(source, random.Random(seed))

    name = head.get("name", path.name.removesuffix(SCENARIO_SUFFIX) if path is not None else "scenario")
    if not isinstance(name, str) or not name.strip():
        raise reader.error("scenario.name", f"expected a non-empty string, got {short_repr(name)}")
    if "duration_s" not in head:
        raise reader.error("scenario.duration_s", "missing: how long the run lasts, in seconds")
    duration_s = reader.number(head["duration_s"], "scenario.duration_s", positive=True,
                               maximum=MAX_DURATION_S)
    sample_ms = reader.number(head.get("sample_ms", DEFAULT_SAMPLE_MS), "scenario.sample_ms",
                              minimum=MIN_SAMPLE_MS, maximum=MAX_SAMPLE_MS)
    description = head.get("description", "")
    if not isinstance(description, str):
        raise reader.error("scenario.description", f"expected a string, got {short_repr(description)}")
    cart_target: Any = cart if cart is not None else head.get("cart")
    if cart_target is None:
        raise reader.error("scenario.cart", "missing: the cart to run (short name, module:Class or path.py:Class)")
    if isinstance(cart_target, str) and cart is None and (cart_target.split(":")[0].endswith(".py")) and path is not None:
        module, _, class_name = cart_target.partition(":")
        resolved = (path.parent / module).resolve()
        cart_target = f"{resolved}:{class_name}" if class_name else str(resolved)
    if not isinstance(cart_target, (str, type)):
        raise reader.error("scenario.cart", f"expected a string, got {short_repr(cart_target)}")
    config_path = head.get("config")
    if config_path is not None:
        if not isinstance(config_path, str):
            raise reader.error("scenario.config", f"expected the path of a bench config (changes to it go in a "
                                                  f"[config] table of their own), got {short_repr(config_path)}")
        base = path.parent if path is not None else Path.cwd()
        config_path = str((base / config_path).resolve()) if not Path(config_path).is_absolute() else config_path
        if not Path(config_path).is_file():
            raise reader.error("scenario.config", f"no such file {config_path!r}")
    plot = head.get("plot", [])
    if not isinstance(plot, list) or not all(isinstance(item, str) for item in plot):
        raise reader.error("scenario.plot", f"expected a list of series names, got {short_repr(plot)}")

    run, bench_settings, vocabulary = _resolve_cart(reader, cart_target, config_path, patch)
    cart_class = run.cart_class
    steps_raw = raw.get("step", [])
    if not isinstance(steps_raw, list):
        raise reader.error("step", f"expected an array of tables ([[step]]), got {short_repr(steps_raw)}")
    if len(steps_raw) > MAX_STEPS:
        raise reader.error("step", f"{len(steps_raw)} steps: a scenario has at most {MAX_STEPS}")
    context = _StepContext(reader, cart_class, vocabulary, duration_s)
    steps = [context.step(number, entry) for number, entry in enumerate(steps_raw, start=1)]
    for series in plot:
        context.check_series(series, "scenario.plot")
    return Scenario(
        path=path, name=name.strip(), cart_target=cart_target, config_path=run.config_path,
        duration_s=duration_s, seed=seed, steps=steps, plot=list(plot), sample_ms=sample_ms,
        description=description, config_patch=patch, randomised=reader.drew, cart_class=cart_class, run=run,
        bench_settings=bench_settings, vocabulary=vocabulary,
    )


def _resolve_cart(reader: _Reader, target: str | type, config_path: str | None,
                  patch: Mapping[str, Any]) -> tuple[Any, Any, Any]:
    """The cart run (class, config with the patch laid over it) and the bench's vocabulary."""
    from ladder.session import CartRun, bench_module, check_bench

    try:
        run = CartRun(target, config_path, bench=True,
                      patch=(lambda raw: merge_config(raw, patch)) if patch else None)
    except LadderError as error:
        raise reader.error("scenario.cart", str(error)) from None
    if run.bench_table is None:
        raise reader.error("scenario.config", f"{run.source} has no [bench] table: a scenario needs the "
                                              "simulated peers a bench config names")
    try:
        settings = check_bench(run, reader.source)
        vocabulary = bench_module(run, reader.source).BenchVocabulary(settings.simulators, run.config or {})
    except (ValueError, LadderError) as error:
        raise reader.error("scenario.config", str(error)) from None
    return run, settings, vocabulary


class _StepContext:
    """Checks steps against the cart's fields and the bench's devices."""

    def __init__(self, reader: _Reader, cart_class: type, vocabulary: Any, duration_s: float) -> None:
        self.reader = reader
        self.fields = {f.name: f for f in fields_of(cart_class)}
        self.loops = [loop_class.__name__ for loop_class, _ in discover_loops(cart_class)]
        self.cart_name = cart_class.__name__
        self.vocabulary = vocabulary
        self.duration_s = duration_s

    def check_series(self, series: str, where: str) -> str:
        if ":" in series:
            device, _, key = series.rpartition(".")
            try:
                device_name, key = self.vocabulary.check_key(device, key, where)
            except ValueError as error:
                raise ScenarioError(f"{self.reader.source}: {error}") from None
            return f"{device_name}.{key}"
        if series not in self.fields:
            raise self.reader.error(where, f"{series!r} is no field of {self.cart_name} "
                                           f"(fields: {', '.join(self.fields)}) nor SIM:DEVICE.key")
        return series

    def step(self, number: int, entry: Any) -> Step:
        reader = self.reader
        where = f"step {number}"
        table = reader.table(entry, where)
        reader.only_keys(table, STEP_KEYS, where)
        if "at_s" not in table:
            raise reader.error(f"{where}.at_s", "missing: when the step happens, in seconds after the loops started")
        drawn = isinstance(table["at_s"], Mapping)
        at_s = reader.number(table["at_s"], f"{where}.at_s", drawable=True, maximum=MAX_DURATION_S)
        if at_s >= self.duration_s:
            raise reader.error(f"{where}.at_s", f"{at_s:g} s is not before the run's end (duration_s "
                                                f"{self.duration_s:g}): the step would not run")
        name = table.get("name", "")
        if not isinstance(name, str):
            raise reader.error(f"{where}.name", f"expected a string, got {short_repr(name)}")
        values = self.set_values(table.get("set", {}), f"{where}.set")
        fault = self.fault(table["fault"], f"{where}.fault", at_s) if "fault" in table else None
        raw_expect = table.get("expect", [])
        if isinstance(raw_expect, Mapping):
            raw_expect = [raw_expect]
        if not isinstance(raw_expect, list):
            raise reader.error(f"{where}.expect", f"expected a table or a list of tables, got {short_repr(raw_expect)}")
        many = len(raw_expect) > 1
        expectations = tuple(
            self.expectation(number, index, item, f"{where}.expect" + (f"[{index}]" if many else ""), at_s)
            for index, item in enumerate(raw_expect, start=1)
        )
        if not values and fault is None and not expectations:
            raise reader.error(where, "does nothing: give set, fault or expect")
        return Step(number, at_s, values, fault, expectations, name, drawn)

    def set_values(self, raw: Any, where: str) -> dict[str, Any]:
        table = self.reader.table(raw, where)
        upper = {name: f for name, f in self.fields.items() if f.kind is FieldKind.UPPER_IO}
        values = {}
        for name, value in table.items():
            if name not in upper:
                raise self.reader.error(f"{where}.{key_text(name)}", f"not an upper_io field of {self.cart_name} "
                                                                     f"(upper_io: {', '.join(upper) or 'none'})")
            try:
                values[name] = upper[name].coerce(value, parse_text=False)
            except FieldValueError as error:
                raise self.reader.error(f"{where}.{key_text(name)}", error.problem) from None
        return values

    def fault(self, raw: Any, where: str, at_s: float) -> Fault:
        reader = self.reader
        table = reader.table(raw, where)
        for key in ("simulator", "kind"):
            if key not in table:
                raise reader.error(f"{where}.{key}", "missing")
        arguments = {key: value for key, value in table.items() if key not in FAULT_KEYS}
        for key, value in list(arguments.items()):
            if isinstance(value, Mapping):
                arguments[key] = reader.draw(value, f"{where}.{key_text(key)}")
        for_s = None
        if "for_s" in table:
            for_s = reader.number(table["for_s"], f"{where}.for_s", positive=True, drawable=True,
                                  maximum=MAX_DURATION_S)
        try:
            call = self.vocabulary.check_fault(table["simulator"], table.get("device"), table["kind"], arguments,
                                               f"{reader.source}: {where}")
        except ValueError as error:
            raise ScenarioError(str(error)) from None
        if for_s is not None:
            if call.ends is None:
                raise reader.error(f"{where}.for_s", f"fault {call.kind} has no end to inject after for_s "
                                                     "(it happens at once)")
            if at_s + for_s >= self.duration_s:
                raise reader.error(f"{where}.for_s", f"the fault ends at {at_s + for_s:g} s, not before the run's "
                                                     f"end (duration_s {self.duration_s:g}): its end would not run")
        return Fault(table["simulator"], call.device, call.kind, call.arguments, for_s, call.ends)

    def expectation(self, step: int, number: int, raw: Any, where: str, at_s: float) -> Expectation:
        reader = self.reader
        table = reader.table(raw, where)
        subjects = [key for key in ("field", "device", "toast", "no_toast", "loop") if key in table]
        if len(subjects) != 1:
            raise reader.error(where, "name exactly one of field, device (with key), toast, no_toast, loop; got "
                                      + (", ".join(subjects) or "none"))
        subject = subjects[0]
        label = table.get("name", "")
        if not isinstance(label, str):
            raise reader.error(f"{where}.name", f"expected a string, got {short_repr(label)}")
        if subject == "loop":
            return self.loop_expectation(step, number, table, where, label)
        allowed = {
            "field": ("field", *COMPARISONS, "tolerance", *TIMING_KEYS, "name"),
            "device": ("device", "key", *COMPARISONS, "tolerance", *TIMING_KEYS, "name"),
            "toast": ("toast", "level", "within_s", "after_s", "name"),
            "no_toast": ("no_toast", "level", "throughout_s", "until_s", "after_s", "name"),
        }[subject]
        reader.only_keys(table, allowed, where)
        after_s = reader.number(table.get("after_s", 0.0), f"{where}.after_s", maximum=MAX_DURATION_S)
        span_s = until_s = None
        timings = [key for key in ("within_s", "throughout_s", "until_s") if key in table]
        if len(timings) > 1:
            raise reader.error(where, f"give one of within_s, throughout_s, until_s (got {', '.join(timings)})")
        if timings:
            key = timings[0]
            if key == "until_s":
                until_s = reader.number(table[key], f"{where}.until_s", maximum=MAX_DURATION_S)
                if until_s < at_s + after_s:
                    raise reader.error(f"{where}.until_s", f"{until_s:g} s is before the window starts "
                                                           f"({at_s + after_s:g} s)")
            else:
                span_s = reader.number(table[key], f"{where}.{key}", maximum=MAX_DURATION_S)
        mode = "throughout" if timings[:1] in (["throughout_s"], ["until_s"]) or subject == "no_toast" else "within"
        comparisons: tuple[Comparison, ...] = ()
        level = None
        if subject in ("toast", "no_toast"):
            pattern = table[subject]
            if not isinstance(pattern, str):
                raise reader.error(f"{where}.{subject}", f"expected a regular expression, got {short_repr(pattern)}")
            try:
                re.compile(pattern)
            except re.error as error:
                raise reader.error(f"{where}.{subject}", f"not a regular expression: {error}") from None
            series = pattern
            level = table.get("level")
            if level is not None and level not in ("debug", "info", "warning", "error"):
                raise reader.error(f"{where}.level", f"expected debug, info, warning or error, got {short_repr(level)}")
        else:
            if not timings:
                raise reader.error(where, "say when: within_s (holds at some time in the window), throughout_s "
                                          "(holds all through it) or until_s (all through, to that time)")
            if subject == "field":
                name = table["field"]
                if not isinstance(name, str) or name not in self.fields:
                    raise reader.error(f"{where}.field", f"{short_repr(name)} is no field of {self.cart_name} "
                                                         f"(fields: {', '.join(self.fields)})")
                series = name
            else:
                if "key" not in table:
                    raise reader.error(f"{where}.key", "missing: which of the device's values")
                try:
                    device, key = self.vocabulary.check_key(table["device"], table["key"], f"{reader.source}: {where}")
                except ValueError as error:
                    raise ScenarioError(str(error)) from None
                series = f"{device}.{key}"
            comparisons = self.comparisons(table, where)
        expectation = Expectation(step, number, subject, series, mode, comparisons, after_s, span_s, until_s, level,
                                  label=label)
        _, end = expectation.window(at_s, self.duration_s)
        if end > self.duration_s + 1e-9:
            raise reader.error(where, f"its window ends at {end:g} s, after the run's end (duration_s "
                                      f"{self.duration_s:g}): the evidence would not be whole")
        return expectation

    def comparisons(self, table: Mapping[str, Any], where: str) -> tuple[Comparison, ...]:
        reader = self.reader
        tolerance = reader.number(table.get("tolerance", 0.0), f"{where}.tolerance")
        found = []
        for operator in COMPARISONS:
            if operator not in table:
                continue
            operand = table[operator]
            if operator == "matches":
                if not isinstance(operand, str):
                    raise reader.error(f"{where}.matches", f"expected a regular expression, got {short_repr(operand)}")
                try:
                    re.compile(operand)
                except re.error as error:
                    raise reader.error(f"{where}.matches", f"not a regular expression: {error}") from None
            elif operator in ("equals", "not_equals"):
                if not isinstance(operand, (int, float, str, bool)):
                    raise reader.error(f"{where}.{operator}", f"expected a number, text, boolean or "
                                                              f"\"{UNKNOWN}\", got {short_repr(operand)}")
                if operand == UNKNOWN:
                    operand = UNKNOWN_VALUE
            elif not _is_number(operand):
                raise reader.error(f"{where}.{operator}", f"expected a number, got {short_repr(operand)}")
            found.append(Comparison(operator, operand, tolerance))
        if not found:
            raise reader.error(where, f"say what must hold: one or more of {', '.join(COMPARISONS)}")
        if "tolerance" in table and not any(c.operator in ("equals", "not_equals") and _is_number(c.operand)
                                            for c in found):
            raise reader.error(f"{where}.tolerance", "applies to equals / not_equals with a number only")
        return tuple(found)

    def loop_expectation(self, step: int, number: int, table: Mapping[str, Any], where: str,
                         label: str) -> Expectation:
        reader = self.reader
        reader.only_keys(table, ("loop", "name", *LOOP_KEYS), where)
        loop = table["loop"]
        if not isinstance(loop, str) or (loop != "*" and loop not in self.loops):
            raise reader.error(f"{where}.loop", f"{short_repr(loop)} is no loop of {self.cart_name} "
                                                f"(loops: {', '.join(self.loops)}, or \"*\" for every one)")
        checks = []
        for key in LOOP_KEYS:
            if key not in table:
                continue
            value = table[key]
            if isinstance(value, Mapping):
                reader.only_keys(value, ("equals", "not_equals", "at_least", "at_most", "above", "below", "tolerance"),
                                 f"{where}.{key}")
                checks += [(key, c) for c in self.comparisons(value, f"{where}.{key}")]
            elif isinstance(value, (int, float, str)) and not isinstance(value, bool):
                checks.append((key, Comparison("equals", value)))
            else:
                raise reader.error(f"{where}.{key}", f"expected a number or a table such as {{ at_most = 5 }}, "
                                                     f"got {short_repr(value)}")
        if not checks:
            raise reader.error(where, f"say which statistics: one or more of {', '.join(LOOP_KEYS)}")
        return Expectation(step, number, "loop", loop, "at_end", loop_checks=tuple(checks), label=label)
