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
  number (equal to it) or a table of comparisons (``{ at_most = 5 }``). With ``key`` (``state``,
  ``iteration``, ``ticks``, ``restarts``, ``errors``) and a timing key, the loop's value on the
  timeline (series ``loop:NAME.KEY``), compared as a field is: ``{ loop = "Control", key =
  "state", equals = "restarting", throughout_s = 0.9, after_s = 0.05 }`` (no tick runs while it
  is "restarting").
- ``when = { ... }`` on a field, device, loop-key, toast or no_toast expectation (a response
  check): the window opens at the moment the condition first holds at or after the step (a
  value: ``field``, ``device`` + ``key`` or ``loop`` + ``key`` with comparisons; or ``toast =
  PATTERN`` with an optional ``level``), not at the step; ``after_s`` counts from then. A
  condition that never holds fails the expectation, saying so.

Repeating steps: ``every_s = P`` with ``until_s = T`` (the last repeat at or before T) or
``count = N`` runs the step's writes every P seconds from ``at_s``; a value ``{ ramp = [first,
last] }`` goes linearly from the first repeat to the last, each repeat's value checked with the
field's rules at load. A repeating step writes only (no fault); its expectations are anchored at
its first repeat.

Refused writes: ``refused = true`` on a step with ``set``: the values are not checked at load
(only that the fields are upper IO); at run time each is written as an operator would
(``host.write_field``) and must be refused, the field unchanged; the refusal is a ``refused``
event on the timeline, a write that was taken is the step's failure.

Loop faults: ``fault = { loop = "Control", kind = "raise", count = 1 }`` (or ``for_s = S``;
``message`` the exception's text): the loop's ticks raise in place of ``operation()``
(``host.inject_loop_fault``), so the loop fails, is toasted and restarts as its parameters say.

After shutdown: ``[after_shutdown]`` judges the devices (``device``, ``key``) and fields as the
cart's ``shutdown()`` left them (read once it returned; the simulators outlive it), with
comparisons only. ``drives_safe = true`` (the default, on every scenario) checks every
simulated drive disabled and commanded to zero, as the bench plugin's
``BenchVocabulary.after_shutdown_checks()`` says for each kind of drive; ``drives_safe =
false`` turns that off; ``expect = [...]`` adds checks of your own.

Tables: ``[table] columns = ["speed", "fault_at_s"], rows = [[0.5, 1.0], [1.0, 2.0]]`` (and
optionally ``names = [...]``) makes the file one scenario per row, each judged, reported and
collected on its own (``NAME [ROW]``). ``${COLUMN}`` anywhere in the file is the row's value: a
string that is only the placeholder becomes the value as it is (``at_s = "${fault_at_s}"`` is a
number), one inside other text becomes text. Every column must be used; every row is checked
whole at load (errors say ``FILE: row 2 (speed=1, fault_at_s=2): step 3...``).
:func:`load_scenarios` reads every row, ``load_scenario(path, row=N)`` one.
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
STEP_KEYS = ("at_s", "name", "set", "fault", "expect", "every_s", "until_s", "count", "refused")
FAULT_KEYS = ("simulator", "device", "kind", "for_s")
LOOP_FAULT_KEYS = ("loop", "kind", "count", "for_s", "message")
#: Bounds of a repeating step (``every_s``), and of a scenario table's rows.
MIN_EVERY_S = 0.005
MAX_REPEATS = 100_000
MAX_ROWS = 1000
TABLE_KEYS = ("columns", "rows", "names")
AFTER_SHUTDOWN_KEYS = ("drives_safe", "expect")
#: A loop's values on the timeline, as ``loop:NAME.KEY`` (what a timed loop expectation reads).
LOOP_SERIES_KEYS = ("state", "iteration", "ticks", "restarts", "errors")
_PLACEHOLDER = re.compile(r"\$\{([^}]*)\}")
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

    step: int  # 1-based step number; 0 for an after-shutdown expectation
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
    #: A condition whose first holding (at or after the step) opens the window instead of the step.
    when: Condition | None = None

    def window(self, anchor_s: float, duration_s: float) -> tuple[float, float]:
        """The expectation's window in seconds since the loops started, for a step (or, with
        ``when``, the condition's first holding) at ``anchor_s``."""
        if self.mode in ("at_end", "after_shutdown"):
            return duration_s, duration_s
        start = anchor_s + self.after_s
        if self.until_s is not None:
            return start, self.until_s
        return start, duration_s if self.span_s is None else start + self.span_s

    def describe(self) -> str:
        """The expectation in a line: what is compared, how, and when."""
        if self.label:
            return self.label
        if self.mode == "after_shutdown":
            return f"{self.series} " + " and ".join(c.describe() for c in self.comparisons) + " after shutdown()"
        if self.subject == "loop" and self.mode == "at_end":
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
        anchor = "the step" if self.when is None else f"{self.when.describe()} (first at or after the step)"
        if self.after_s:
            when += f", from {self.after_s:g} s after {anchor}"
        elif self.when is not None:
            when += f", from when {anchor}"
        return f"{what} {when}"


@dataclass(frozen=True)
class Condition:
    """What opens a response check's window (``when``): a value meeting its comparisons (a field,
    ``SIM:DEVICE.key``, ``loop:NAME.key``) or a toast matching ``series`` (a regular expression)."""

    subject: str  # "value" or "toast"
    series: str
    comparisons: tuple[Comparison, ...] = ()
    level: str | None = None

    def holds(self, value: Any) -> bool:
        return all(comparison.holds(value) for comparison in self.comparisons)

    def describe(self) -> str:
        if self.subject == "toast":
            return f"a toast matching {self.series!r}" + (f" at level {self.level}" if self.level else "")
        return f"{self.series} " + " and ".join(comparison.describe() for comparison in self.comparisons)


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
    #: A loop fault (``fault = { loop = "Control", kind = "raise" }``): the loop, and how many ticks.
    loop: str | None = None
    count: int | None = None
    message: str = ""

    def describe(self) -> str:
        if self.loop is not None:
            how = f"{self.count} tick(s)" if self.count is not None else f"for {self.for_s:g} s"
            return f"fault loop {self.loop} raise {how}"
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
    #: A repeating step: every ``every_s`` from ``at_s``, ``len(repeats)`` times; each repeat's
    #: values (``repeats[0]`` is ``set``; a ramp differs from repeat to repeat).
    every_s: float | None = None
    repeats: tuple[dict[str, Any], ...] = ()
    ramps: dict[str, tuple[Any, Any]] = field(default_factory=dict)
    #: The writes must be refused at run time (the values are not checked at load).
    refused: bool = False

    @property
    def count(self) -> int:
        """How many times the step runs."""
        return max(1, len(self.repeats))

    def repeat_times(self) -> list[float]:
        """When each repeat is due, in seconds after the loops started."""
        if self.every_s is None:
            return [self.at_s]
        return [self.at_s + index * self.every_s for index in range(self.count)]

    def values(self, repeat: int) -> dict[str, Any]:
        """The values written by repeat ``repeat`` (0-based)."""
        return self.repeats[repeat] if self.repeats else self.set

    def describe_actions(self) -> str:
        parts = []
        if self.set:
            shown = {name: (f"ramp {self.ramps[name][0]!r} .. {self.ramps[name][1]!r}" if name in self.ramps
                            else repr(value)) for name, value in self.set.items()}
            parts.append(("set (to be refused) " if self.refused else "set ")
                         + ", ".join(f"{name} = {value}" for name, value in shown.items()))
        if self.fault is not None:
            parts.append(self.fault.describe())
        text = "; ".join(parts)
        if self.every_s is not None:
            text += f" every {self.every_s:g} s, {self.count} times"
        return text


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
    #: What must hold of the devices (and fields) as the cart's shutdown() left them.
    after_shutdown: tuple[Expectation, ...] = ()
    #: A row of the file's ``[table]`` (1-based) and its name; None for a file without one.
    row: int | None = None
    row_name: str = ""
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
        """Every step's expectations, then the after-shutdown ones."""
        return [expectation for step in self.steps for expectation in step.expect] + list(self.after_shutdown)

    @property
    def stem(self) -> str:
        """The file's name without ``.scenario.toml``, and the row (``-row2``) of a table's row:
        what a picture or a recording of the run is named by."""
        base = Path(self.source).name.removesuffix(SCENARIO_SUFFIX).removesuffix(".toml")
        return base if self.row is None else f"{base}-row{self.row}"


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


def _read_file(path: Path) -> dict[str, Any]:
    try:
        size = path.stat().st_size
    except OSError:
        size = 0  # read_toml says what is wrong with the path
    if size > MAX_SCENARIO_BYTES:
        raise ScenarioError(f"{path}: {size} bytes: a scenario file is at most {MAX_SCENARIO_BYTES} bytes")
    try:
        return read_toml(str(path))
    except LadderError as error:
        raise ScenarioError(str(error)) from None


def load_scenario(
    path: str | Path,
    *,
    cart: str | type | None = None,
    seed: int | None = None,
    row: int | None = None,
) -> Scenario:
    """Read and check the scenario at ``path``; ``cart`` runs another cart than the file names
    (e.g. a deliberately broken one), ``seed`` overrides the file's seed, ``row`` picks a row
    (1-based) of the file's ``[table]`` (a file with one needs it: :func:`load_scenarios` reads
    every row).

    Raises :class:`ScenarioError` naming the file, step and key of the first problem.
    """
    path = Path(path)
    raw = _read_file(path)
    try:
        return scenario_from_mapping(raw, path, cart=cart, seed=seed, row=row)
    except RecursionError:
        raise ScenarioError(f"{path}: its tables nest too deep to be read") from None


def load_scenarios(
    path: str | Path,
    *,
    cart: str | type | None = None,
    seed: int | None = None,
) -> list[Scenario]:
    """Every scenario a file holds: one per row of its ``[table]``, else the one. All are
    checked before any is returned; the first problem raises :class:`ScenarioError`."""
    path = Path(path)
    raw = _read_file(path)
    try:
        rows = table_rows(raw, str(path))
        if not rows:
            return [scenario_from_mapping(raw, path, cart=cart, seed=seed)]
        return [scenario_from_mapping(raw, path, cart=cart, seed=seed, row=number)
                for number in range(1, len(rows) + 1)]
    except RecursionError:
        raise ScenarioError(f"{path}: its tables nest too deep to be read") from None


def table_rows(raw: Mapping[str, Any], source: str) -> list[str]:
    """The names of the rows of a scenario file's ``[table]`` (empty: it has none), checked.

    ``[table]`` has ``columns`` (names, each used as ``${NAME}`` somewhere in the file),
    ``rows`` (lists of values, one per column) and optionally ``names`` (one per row; by default
    a row is named by its values, ``speed=0.5, fault_at_s=1``).
    """
    if "table" not in raw:
        return []
    probe = _Reader(source, random.Random(0))
    table = probe.table(raw["table"], "table")
    probe.only_keys(table, TABLE_KEYS, "table")
    columns = table.get("columns")
    if (not isinstance(columns, list) or not columns
            or not all(isinstance(c, str) and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", c) for c in columns)):
        raise probe.error("table.columns", f"expected a list of names (letters, digits, _), got {short_repr(columns)}")
    if len(set(columns)) != len(columns):
        raise probe.error("table.columns", f"a column is named twice in {short_repr(columns)}")
    rows = table.get("rows")
    if not isinstance(rows, list) or not rows:
        raise probe.error("table.rows", f"expected a list of rows ([[...], [...]]), got {short_repr(rows)}")
    if len(rows) > MAX_ROWS:
        raise probe.error("table.rows", f"{len(rows)} rows: a table has at most {MAX_ROWS}")
    for number, values in enumerate(rows, start=1):
        if not isinstance(values, list) or len(values) != len(columns):
            raise probe.error(f"table.rows[{number}]", f"expected {len(columns)} values ({', '.join(columns)}), "
                                                       f"got {short_repr(values)}")
        for column, value in zip(columns, values):
            if not isinstance(value, (bool, int, float, str)):
                raise probe.error(f"table.rows[{number}]", f"{column}: expected a number, text or boolean, "
                                                           f"got {short_repr(value)}")
    names = table.get("names")
    if names is None:
        names = [", ".join(f"{column}={_shown_plain(value)}" for column, value in zip(columns, values))
                 for values in rows]
    elif (not isinstance(names, list) or len(names) != len(rows)
          or not all(isinstance(name, str) and name.strip() for name in names)):
        raise probe.error("table.names", f"expected {len(rows)} non-empty names (one per row), got {short_repr(names)}")
    if len(set(names)) != len(names):
        raise probe.error("table.names" if "names" in table else "table.rows", "two rows have one name: "
                                                                               f"{short_repr(names)}")
    used = set()
    _walk_placeholders({key: value for key, value in raw.items() if key != "table"}, used.add)
    unused = [column for column in columns if column not in used]
    if unused:
        raise probe.error("table.columns", f"{', '.join(unused)} is used nowhere (write ${{{unused[0]}}} "
                                           "where its value goes)")
    return [name.strip() for name in names]


def _shown_plain(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value).lower() if isinstance(value, bool) else str(value)


def _walk_placeholders(value: Any, found: Any) -> None:
    if isinstance(value, str):
        for match in _PLACEHOLDER.finditer(value):
            found(match.group(1))
    elif isinstance(value, Mapping):
        for item in value.values():
            _walk_placeholders(item, found)
    elif isinstance(value, list):
        for item in value:
            _walk_placeholders(item, found)


def _substitute(value: Any, values: Mapping[str, Any], reader: _Reader, where: str) -> Any:
    """``value`` with each ``${COLUMN}`` replaced: a text that is one placeholder becomes the
    row's value as it is (a number stays a number); one inside other text, the value as text."""
    if isinstance(value, str):
        for match in _PLACEHOLDER.finditer(value):
            if match.group(1) not in values:
                raise reader.error(where, f"{match.group(0)} names no column of [table] "
                                          f"(columns: {', '.join(values)})")
        whole = _PLACEHOLDER.fullmatch(value)
        if whole is not None:
            return values[whole.group(1)]
        return _PLACEHOLDER.sub(lambda match: _shown_plain(values[match.group(1)]), value)
    if isinstance(value, Mapping):
        return {key: _substitute(item, values, reader, f"{where}.{key_text(key)}" if where else key_text(key))
                for key, item in value.items()}
    if isinstance(value, list):
        return [_substitute(item, values, reader, f"step {index}" if where == "step" else f"{where}[{index}]")
                for index, item in enumerate(value, start=1)]
    return value


def scenario_from_mapping(
    raw: Mapping[str, Any],
    path: Path | None,
    *,
    cart: str | type | None = None,
    seed: int | None = None,
    row: int | None = None,
) -> Scenario:
    """A scenario from a parsed file (``path`` names it and anchors its relative paths); ``row``
    the row of its ``[table]`` to fill its placeholders with (1-based)."""
    source = str(path) if path is not None else "scenario"
    probe = _Reader(source, random.Random(0))
    probe.only_keys(raw, ("scenario", "config", "step", "table", "after_shutdown"), "")
    row_names = table_rows(raw, source)
    row_name = ""
    head_name = raw.get("scenario", {}).get("name", "") if isinstance(raw.get("scenario"), Mapping) else ""
    named_by_row = isinstance(head_name, str) and _PLACEHOLDER.search(head_name) is not None
    if row_names:
        if row is None:
            raise probe.error("table", f"has {len(row_names)} rows: load_scenarios() reads every row, "
                                       "load_scenario(path, row=N) one")
        if isinstance(row, bool) or not isinstance(row, int) or not 1 <= row <= len(row_names):
            raise probe.error("table", f"no row {row!r} (rows 1 to {len(row_names)})")
        row_name = row_names[row - 1]
        source = f"{source}: row {row} ({row_name})"
        probe = _Reader(source, random.Random(0))
        table = raw["table"]
        values = dict(zip(table["columns"], table["rows"][row - 1]))
        raw = {key: (_substitute(value, values, probe, key) if key != "table" else value)
               for key, value in raw.items()}
    elif row is not None:
        raise probe.error("", f"row {row!r}: the file has no [table]")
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
    if row_name and not named_by_row:
        name = f"{name.strip()} [{row_name}]"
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
    after_shutdown = context.after_shutdown(raw.get("after_shutdown", {}), "after_shutdown")
    return Scenario(
        path=path, name=name.strip(), cart_target=cart_target, config_path=run.config_path,
        duration_s=duration_s, seed=seed, steps=steps, plot=list(plot), sample_ms=sample_ms,
        description=description, config_patch=patch, randomised=reader.drew, cart_class=cart_class, run=run,
        bench_settings=bench_settings, vocabulary=vocabulary, after_shutdown=after_shutdown, row=row,
        row_name=row_name,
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


def _expect_entries(reader: _Reader, table: Mapping[str, Any], where: str) -> list[tuple[int, Any, str]]:
    """A table's ``expect`` (one table or a list of them): each entry with its number and place."""
    raw_expect = table.get("expect", [])
    if isinstance(raw_expect, Mapping):
        raw_expect = [raw_expect]
    if not isinstance(raw_expect, list):
        raise reader.error(f"{where}.expect", f"expected a table or a list of tables, got {short_repr(raw_expect)}")
    many = len(raw_expect) > 1
    return [(index, item, f"{where}.expect" + (f"[{index}]" if many else ""))
            for index, item in enumerate(raw_expect, start=1)]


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
        if series.startswith("loop:"):
            loop, _, key = series[len("loop:"):].rpartition(".")
            self.check_loop_key(loop, key, where, where)
            return series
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
        refused = table.get("refused", False)
        if not isinstance(refused, bool):
            raise reader.error(f"{where}.refused", f"expected true or false, got {short_repr(refused)}")
        if refused and not table.get("set"):
            raise reader.error(f"{where}.refused", "refused = true needs a set = { FIELD = VALUE } to be refused")
        every_s, count = self.repetition(table, where, at_s)
        if refused and every_s is not None:
            raise reader.error(f"{where}.refused", "a refused write is one step: it cannot repeat (every_s)")
        ramps: dict[str, tuple[Any, Any]] = {}
        repeats: tuple[dict[str, Any], ...] = ()
        if refused:
            values = self.refused_values(table["set"], f"{where}.set")
        else:
            values, ramps, repeats = self.repeated_values(table.get("set", {}), f"{where}.set", count, every_s)
        fault = self.fault(table["fault"], f"{where}.fault", at_s) if "fault" in table else None
        if fault is not None and every_s is not None:
            raise reader.error(f"{where}.fault", "a repeating step (every_s) writes values only; give the fault "
                                                 "a step of its own")
        expectations = tuple(
            self.expectation(number, index, item, at, at_s)
            for index, item, at in _expect_entries(reader, table, where)
        )
        if not values and fault is None and not expectations:
            raise reader.error(where, "does nothing: give set, fault or expect")
        if every_s is not None and not values:
            raise reader.error(f"{where}.every_s", "a repeating step repeats its writes: give set")
        return Step(number, at_s, values, fault, expectations, name, drawn, every_s, repeats, ramps, refused)

    def repetition(self, table: Mapping[str, Any], where: str, at_s: float) -> tuple[float | None, int]:
        """``every_s`` with ``until_s`` (the last repeat at or before it) or ``count``: the period
        and the number of repeats; (None, 1) for a step that runs once."""
        reader = self.reader
        if "every_s" not in table:
            for key in ("until_s", "count"):
                if key in table:
                    raise reader.error(f"{where}.{key}", "belongs to a repeating step: give every_s too")
            return None, 1
        every_s = reader.number(table["every_s"], f"{where}.every_s", minimum=MIN_EVERY_S, maximum=MAX_DURATION_S)
        given = [key for key in ("until_s", "count") if key in table]
        if len(given) != 1:
            raise reader.error(f"{where}.every_s", "say how long it repeats: until_s (seconds after the loops "
                                                   "started) or count (how many times), one of them"
                                                   + (f"; got {', '.join(given)}" if given else ""))
        if given == ["count"]:
            count = table["count"]
            if isinstance(count, bool) or not isinstance(count, int) or count < 1:
                raise reader.error(f"{where}.count", f"expected a whole number >= 1, got {short_repr(count)}")
        else:
            until_s = reader.number(table["until_s"], f"{where}.until_s", maximum=MAX_DURATION_S)
            if until_s < at_s:
                raise reader.error(f"{where}.until_s", f"{until_s:g} s is before the step's at_s ({at_s:g} s)")
            count = int(math.floor((until_s - at_s) / every_s + 1e-9)) + 1
        if count > MAX_REPEATS:
            raise reader.error(f"{where}.{given[0]}", f"{count} repeats: a step repeats at most {MAX_REPEATS} times")
        last = at_s + (count - 1) * every_s
        if last >= self.duration_s:
            raise reader.error(f"{where}.{given[0]}", f"the last repeat is at {last:g} s, not before the run's end "
                                                      f"(duration_s {self.duration_s:g}): it would not run")
        return every_s, count

    def upper_fields(self) -> dict[str, Any]:
        return {name: f for name, f in self.fields.items() if f.kind is FieldKind.UPPER_IO}

    def upper_field(self, name: str, where: str) -> Any:
        upper = self.upper_fields()
        if name not in upper:
            raise self.reader.error(f"{where}.{key_text(name)}", f"not an upper_io field of {self.cart_name} "
                                                                 f"(upper_io: {', '.join(upper) or 'none'})")
        return upper[name]

    def refused_values(self, raw: Any, where: str) -> dict[str, Any]:
        """Values to be refused at run time: the fields must be upper_io; the values are the test."""
        table = self.reader.table(raw, where)
        for name in table:
            self.upper_field(name, where)
        return table

    def repeated_values(self, raw: Any, where: str, count: int, every_s: float | None
                        ) -> tuple[dict[str, Any], dict[str, tuple[Any, Any]], tuple[dict[str, Any], ...]]:
        """The first repeat's values, the ramps (``{ ramp = [first, last] }``, linear over the
        repeats) and every repeat's values, each checked with its field's rules."""
        reader = self.reader
        table = reader.table(raw, where)
        ramps: dict[str, tuple[Any, Any]] = {}
        constant: dict[str, Any] = {}
        for name, value in table.items():
            field_ = self.upper_field(name, where)
            key = f"{where}.{key_text(name)}"
            if isinstance(value, Mapping):
                reader.only_keys(value, ("ramp",), key)
                ends = value.get("ramp")
                if (not isinstance(ends, list) or len(ends) != 2
                        or not all(_is_number(end) and math.isfinite(end) for end in ends)):
                    raise reader.error(f"{key}.ramp", f"expected [first, last] (numbers), got {short_repr(ends)}")
                if every_s is None:
                    raise reader.error(f"{key}.ramp", "a ramp needs a repeating step (every_s with until_s or count)")
                ramps[name] = (ends[0], ends[1])
                continue
            try:
                constant[name] = field_.coerce(value, parse_text=False)
            except FieldValueError as error:
                raise reader.error(key, error.problem) from None
        repeats = []
        for index in range(count if every_s is not None else 0):
            values = dict(constant)
            for name, (first, last) in ramps.items():
                value = first if count == 1 else first + (last - first) * index / (count - 1)
                if isinstance(self.fields[name].default, int) and not isinstance(self.fields[name].default, bool):
                    value = round(value)
                else:
                    value = round(float(value), 9)
                try:
                    values[name] = self.fields[name].coerce(value, parse_text=False)
                except FieldValueError as error:
                    raise reader.error(f"{where}.{key_text(name)}.ramp", f"repeat {index + 1} of {count} "
                                                                        f"({value!r}): {error.problem}") from None
            repeats.append({name: values[name] for name in table})
        first_values = repeats[0] if repeats else constant
        return dict(first_values), ramps, tuple(repeats)

    def fault(self, raw: Any, where: str, at_s: float) -> Fault:
        reader = self.reader
        table = reader.table(raw, where)
        if "loop" in table:
            return self.loop_fault(table, where, at_s)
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

    def loop_fault(self, table: Mapping[str, Any], where: str, at_s: float) -> Fault:
        """``{ loop = NAME, kind = "raise", count = N | for_s = S, message = TEXT }``: the loop's
        ticks raise in place of operation() (``host.inject_loop_fault``)."""
        reader = self.reader
        reader.only_keys(table, LOOP_FAULT_KEYS, where)
        loop = table["loop"]
        if not isinstance(loop, str) or loop not in self.loops:
            raise reader.error(f"{where}.loop", f"{short_repr(loop)} is no loop of {self.cart_name} "
                                                f"(loops: {', '.join(self.loops)})")
        kind = table.get("kind")
        if kind != "raise":
            raise reader.error(f"{where}.kind", f"a loop fault's kind is \"raise\" (its ticks raise in place of "
                                                f"operation()), got {short_repr(kind)}")
        if "count" in table and "for_s" in table:
            raise reader.error(where, "give count (ticks that raise) or for_s (seconds of raising), not both")
        count = None
        for_s = None
        if "for_s" in table:
            for_s = reader.number(table["for_s"], f"{where}.for_s", positive=True, drawable=True,
                                  maximum=MAX_DURATION_S)
            if at_s + for_s >= self.duration_s:
                raise reader.error(f"{where}.for_s", f"the fault ends at {at_s + for_s:g} s, not before the run's "
                                                     f"end (duration_s {self.duration_s:g})")
        else:
            count = table.get("count", 1)
            if isinstance(count, bool) or not isinstance(count, int) or count < 1:
                raise reader.error(f"{where}.count", f"expected a whole number >= 1, got {short_repr(count)}")
        message = table.get("message", f"injected fault in loop {loop} (scenario)")
        if not isinstance(message, str) or not message:
            raise reader.error(f"{where}.message", f"expected a non-empty string, got {short_repr(message)}")
        return Fault("", f"loop:{loop}", "raise", {}, for_s, None, loop=loop, count=count, message=message)

    def check_loop_key(self, loop: Any, key: Any, where_loop: str, where_key: str) -> None:
        """A loop's timeline value (``loop:NAME.KEY``): the loop must be the cart's, the key known."""
        if not isinstance(loop, str) or loop not in self.loops:
            raise self.reader.error(where_loop, f"{short_repr(loop)} is no loop of {self.cart_name} "
                                                f"(loops: {', '.join(self.loops)})")
        if key not in LOOP_SERIES_KEYS:
            raise self.reader.error(where_key, f"a loop's timeline has no key {short_repr(key)} "
                                               f"(keys: {', '.join(LOOP_SERIES_KEYS)})")

    def condition(self, raw: Any, where: str) -> Condition:
        """A ``when`` table: a field, device (with key) or loop (with key) and comparisons, or a
        toast (a regular expression, with an optional level)."""
        reader = self.reader
        table = reader.table(raw, where)
        subjects = [key for key in ("field", "device", "loop", "toast") if key in table]
        if len(subjects) != 1:
            raise reader.error(where, "name exactly one of field, device (with key), loop (with key), toast; got "
                                      + (", ".join(subjects) or "none"))
        subject = subjects[0]
        if subject == "toast":
            reader.only_keys(table, ("toast", "level"), where)
            return Condition("toast", self.pattern(table["toast"], f"{where}.toast"),
                             level=self.level(table.get("level"), where))
        allowed = (subject, *(("key",) if subject != "field" else ()), *COMPARISONS, "tolerance")
        reader.only_keys(table, allowed, where)
        return Condition("value", self.value_series(subject, table, where), self.comparisons(table, where))

    def pattern(self, pattern: Any, where: str) -> str:
        if not isinstance(pattern, str):
            raise self.reader.error(where, f"expected a regular expression, got {short_repr(pattern)}")
        try:
            re.compile(pattern)
        except re.error as error:
            raise self.reader.error(where, f"not a regular expression: {error}") from None
        return pattern

    def level(self, level: Any, where: str) -> str | None:
        if level is not None and level not in ("debug", "info", "warning", "error"):
            raise self.reader.error(f"{where}.level", f"expected debug, info, warning or error, got {short_repr(level)}")
        return level

    def value_series(self, subject: str, table: Mapping[str, Any], where: str) -> str:
        """The timeline series a field, device or loop expectation reads."""
        reader = self.reader
        if subject == "field":
            name = table["field"]
            if not isinstance(name, str) or name not in self.fields:
                raise reader.error(f"{where}.field", f"{short_repr(name)} is no field of {self.cart_name} "
                                                     f"(fields: {', '.join(self.fields)})")
            return name
        if "key" not in table:
            raise reader.error(f"{where}.key", "missing: which of the device's values" if subject == "device"
                               else f"missing: which of the loop's values ({', '.join(LOOP_SERIES_KEYS)})")
        if subject == "loop":
            self.check_loop_key(table["loop"], table["key"], f"{where}.loop", f"{where}.key")
            return f"loop:{table['loop']}.{table['key']}"
        try:
            device, key = self.vocabulary.check_key(table["device"], table["key"], f"{reader.source}: {where}")
        except ValueError as error:
            raise ScenarioError(str(error)) from None
        return f"{device}.{key}"

    def after_shutdown(self, raw: Any, where: str) -> tuple[Expectation, ...]:
        """``[after_shutdown]``: ``drives_safe`` (default true: every simulated drive disabled and
        commanded to zero, as the bench knows its drives) and ``expect``, what else must hold of
        the devices and fields as ``shutdown()`` left them."""
        reader = self.reader
        table = reader.table(raw, where)
        reader.only_keys(table, AFTER_SHUTDOWN_KEYS, where)
        drives_safe = table.get("drives_safe", True)
        if not isinstance(drives_safe, bool):
            raise reader.error(f"{where}.drives_safe", f"expected true or false, got {short_repr(drives_safe)}")
        expectations: list[Expectation] = []
        if drives_safe:
            checks = getattr(self.vocabulary, "after_shutdown_checks", None)
            for device, key, operator, operand in (checks() if checks is not None else []):
                expectations.append(Expectation(0, len(expectations) + 1, "device", f"{device}.{key}",
                                                "after_shutdown", (Comparison(operator, operand),)))
        for index, item, at in _expect_entries(reader, table, where):
            entry = reader.table(item, at)
            subjects = [key for key in ("field", "device") if key in entry]
            if len(subjects) != 1:
                raise reader.error(at, "name exactly one of field, device (with key); got "
                                       + (", ".join(subjects) or "none"))
            reader.only_keys(entry, (subjects[0], *(("key",) if subjects[0] == "device" else ()), *COMPARISONS,
                                     "tolerance", "name"), at)
            label = entry.get("name", "")
            if not isinstance(label, str):
                raise reader.error(f"{at}.name", f"expected a string, got {short_repr(label)}")
            expectations.append(Expectation(0, len(expectations) + 1, subjects[0],
                                            self.value_series(subjects[0], entry, at), "after_shutdown",
                                            self.comparisons(entry, at), label=label))
        return tuple(expectations)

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
        if subject == "loop" and "key" not in table:
            return self.loop_expectation(step, number, table, where, label)
        allowed = {
            "field": ("field", *COMPARISONS, "tolerance", *TIMING_KEYS, "name", "when"),
            "device": ("device", "key", *COMPARISONS, "tolerance", *TIMING_KEYS, "name", "when"),
            "loop": ("loop", "key", *COMPARISONS, "tolerance", *TIMING_KEYS, "name", "when"),
            "toast": ("toast", "level", "within_s", "after_s", "name", "when"),
            "no_toast": ("no_toast", "level", "throughout_s", "until_s", "after_s", "name", "when"),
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
                if until_s < at_s + after_s and "when" not in table:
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
            series = self.value_series(subject, table, where)
            comparisons = self.comparisons(table, where)
        when = self.condition(table["when"], f"{where}.when") if "when" in table else None
        expectation = Expectation(step, number, subject, series, mode, comparisons, after_s, span_s, until_s, level,
                                  label=label, when=when)
        _, end = expectation.window(at_s, self.duration_s)
        if end > self.duration_s + 1e-9 and when is None:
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
