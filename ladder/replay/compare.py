"""Comparing two runs of a cart, series by series, robust to real-time jitter and a tick's phase.

Two runs of the same writes and faults never sample at the same instants: the loops' ticks, the
recorder's samples, a simulated BMS's report all fall a few ms (or a slow loop's whole tick)
apart. So no sample is compared with the other run's sample at the same instant. Instead a
sample ``(t, v)`` of one run agrees with the other run when the other run takes a value close
to ``v`` at some time within ``t ± time_s``:

- numbers that are floats (speeds, charge) are read as continuous: the other run's values in the
  window span ``[low, high]`` (the value held at the window's start and every sample in it), and
  ``v`` agrees when ``low - tolerance <= v <= high + tolerance``, the tolerance being
  ``absolute + relative * |v|``;
- integers, text and booleans (a control word, a stop reason) are discrete: some value of the
  other run in the window equals ``v`` (integers within the same tolerance);
- unknown (None) agrees with unknown only;
- discrete values one run sampled on its way from a value A to a value B, where the other run
  goes from A straight to B within the window, and which lasted less than the other run's gap
  between those two samples, are a transition the other run's sampling could not see (a drive's
  control word passing 0, 6, 7, 15 within 40 ms, sampled 0, 15 by a run sampling at 10 Hz): they
  agree; so does a value one run saw go from A and back to A between two of the other run's
  samples of A, for less than their gap (a glitch shorter than the sampling is no evidence).

Both directions are checked (a run's sample against the other run), so a spike only one run had
is found too. A series' first divergence is the earliest sample that agrees nowhere in its
window: its time, the value each run held then, and the size (their difference, for numbers).

Samples from before every loop has ticked once are not compared (the fields then hold the
cart's defaults, and how many samples show them is a matter of phase); they still count as the
other run's values in a window.

Toasts agree when the other run posted the same text within ``± time_s``.
"""

from __future__ import annotations

import bisect
import fnmatch
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ladder.errors import LadderError

#: The name that stands for the toasts in ``--compare`` and ``--tolerance``.
TOASTS = "toasts"
#: Tolerance defaults: numbers within 0.02 + 5 % of their size, everything within 0.5 s (a
#: 5 Hz loop's tick and a simulated BMS's report period, with room for a loaded machine).
DEFAULT_ABSOLUTE = 0.02
DEFAULT_RELATIVE = 0.05
DEFAULT_TIME_S = 0.5
TOLERANCE_KEYS = ("absolute", "relative", "time_s")


@dataclass(frozen=True)
class Tolerance:
    """How close two runs' values must be (``absolute + relative * |value|``) and how far apart
    in time they may come (``time_s``)."""

    absolute: float = DEFAULT_ABSOLUTE
    relative: float = DEFAULT_RELATIVE
    time_s: float = DEFAULT_TIME_S

    def of(self, value: float) -> float:
        """The value tolerance around ``value``."""
        return self.absolute + self.relative * abs(value)

    def describe(self, numeric: bool = True) -> str:
        if not numeric:
            return f"equal within ±{self.time_s:g} s"
        parts = [f"{self.absolute:g}"] if self.absolute or not self.relative else []
        if self.relative:
            parts.append(f"{self.relative * 100:g} %")
        return f"±({' + '.join(parts)}) within ±{self.time_s:g} s"


@dataclass
class Tolerances:
    """The tolerance of each series: the defaults, overridden by rules (a series name or a
    shell-style pattern, and the keys it sets), later rules over earlier ones, key by key."""

    rules: list[tuple[str, dict[str, float]]] = field(default_factory=list)

    def for_series(self, series: str) -> Tolerance:
        tolerance = Tolerance()
        for pattern, values in self.rules:
            if fnmatch.fnmatchcase(series, pattern):
                tolerance = replace(tolerance, **values)
        return tolerance

    def patterns(self) -> list[str]:
        return [pattern for pattern, _ in self.rules]


def _tolerance_number(text: Any, key: str, where: str) -> float:
    """A tolerance key's value: a non-negative finite number (``relative`` also as ``N%``)."""
    value = text
    if isinstance(text, str):
        spoken = text.strip()
        try:
            value = float(spoken[:-1]) / 100.0 if key == "relative" and spoken.endswith("%") else float(
                spoken.removesuffix("s") if key == "time_s" else spoken)
        except ValueError:
            raise LadderError(f"{where}: {key}: expected a number, got {text!r}") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise LadderError(f"{where}: {key}: expected a number of at least 0, got {text!r}")
    return float(value)


def parse_tolerance(text: str) -> tuple[str, dict[str, float]]:
    """``SERIES=SPEC`` from the command line: SPEC is ``KEY=VALUE`` parts joined by commas
    (``absolute=0.05,relative=2%,time_s=0.3``); a bare number is ``absolute``, a bare ``N%``
    ``relative``, a bare ``Ns`` ``time_s``. A :class:`LadderError` names what is wrong."""
    where = f"--tolerance {text!r}"
    series, equals, spec = text.partition("=")
    if not equals or not series.strip() or not spec.strip():
        raise LadderError(f"{where}: expected SERIES=SPEC, e.g. linear_velocity=0.05,time_s=0.3 "
                          f"(keys: {', '.join(TOLERANCE_KEYS)})")
    values: dict[str, float] = {}
    for part in spec.split(","):
        part = part.strip()
        key, has_key, value = part.partition("=")
        if not has_key:
            key, value = ("relative" if part.endswith("%") else "time_s" if part.endswith("s") else "absolute"), part
        key = key.strip()
        if key not in TOLERANCE_KEYS:
            raise LadderError(f"{where}: {key!r}: no such tolerance (keys: {', '.join(TOLERANCE_KEYS)})")
        values[key] = _tolerance_number(value, key, where)
    return series.strip(), values


def read_tolerance_file(path: str | Path) -> list[tuple[str, dict[str, float]]]:
    """A TOML file's ``[tolerance]`` table: ``SERIES = { absolute = ..., relative = ..., time_s =
    ... }`` (patterns too, ``"*"`` for every series); errors name the file, the series and the key."""
    path = Path(path)
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise LadderError(f"--tolerance-file {str(path)!r}: cannot be read: {error.strerror or error}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise LadderError(f"{path}: not TOML: {error}") from None
    unknown = [key for key in document if key != "tolerance"]
    if unknown:
        raise LadderError(f"{path}: {unknown[0]}: unknown table (known: tolerance)")
    table = document.get("tolerance", {})
    if not isinstance(table, dict):
        raise LadderError(f"{path}: tolerance: expected a table of SERIES = {{ ... }}")
    rules = []
    for series, values in table.items():
        where = f"{path}: tolerance.{series}"
        if not isinstance(values, dict):
            raise LadderError(f"{where}: expected a table such as {{ absolute = 0.05, time_s = 0.3 }}, got {values!r}")
        for key in values:
            if key not in TOLERANCE_KEYS:
                raise LadderError(f"{where}: {key}: unknown key (keys: {', '.join(TOLERANCE_KEYS)})")
        rules.append((series, {key: _tolerance_number(value, key, where) for key, value in values.items()}))
    return rules


def check_tolerance_patterns(tolerances: Tolerances, series: Sequence[str]) -> None:
    """Refuse a tolerance for a series that is not compared (a typo would otherwise be silent)."""
    for pattern in tolerances.patterns():
        if pattern != TOASTS and not any(fnmatch.fnmatchcase(name, pattern) for name in series) and pattern != "*":
            raise LadderError(f"--tolerance {pattern!r}: no compared series matches it "
                              f"(compared: {', '.join(series) or 'none'}, {TOASTS})")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _shown(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return repr(value)


@dataclass(frozen=True)
class Divergence:
    """Where two runs disagree: at ``time`` the recorded run held ``recorded`` and the replay
    ``replayed``; ``size`` is their difference for numbers (None otherwise)."""

    time: float
    recorded: Any
    replayed: Any
    size: float | None

    def describe(self) -> str:
        size = f" (differ by {self.size:.4g})" if self.size is not None else ""
        return f"at {self.time:.3f} s: recorded {_shown(self.recorded)}, replay {_shown(self.replayed)}{size}"


@dataclass
class SeriesComparison:
    """One series compared: its tolerance, how many samples, and the divergences found."""

    series: str
    tolerance: Tolerance
    numeric: bool
    samples: int = 0
    first: Divergence | None = None
    largest: Divergence | None = None
    last_time: float | None = None
    count: int = 0
    problem: str | None = None  # a series only one run has

    @property
    def passed(self) -> bool:
        return self.first is None and self.problem is None

    def describe(self) -> str:
        tolerance = self.tolerance.describe(self.numeric)
        if self.problem is not None:
            return f"FAIL {self.series}: {self.problem}"
        if self.first is None:
            return f"PASS {self.series}: {self.samples} samples agree ({tolerance})"
        text = f"FAIL {self.series}: first divergence {self.first.describe()}; {self.count} samples out ({tolerance})"
        if self.largest is not None and self.largest is not self.first and self.largest.size is not None:
            text += f"; largest {self.largest.describe()}"
        if self.last_time is not None and self.last_time > self.first.time:
            text += f"; diverging until {self.last_time:.3f} s"
        return text


@dataclass
class ToastComparison:
    """The toasts compared: those only the recording had, those only the replay had."""

    time_s: float
    compared: int = 0
    missing: list[tuple[float, str]] = field(default_factory=list)  # recorded, not in the replay
    extra: list[tuple[float, str]] = field(default_factory=list)  # in the replay, not recorded
    matched: list[tuple[float, str]] = field(default_factory=list)  # recorded and replayed

    @property
    def passed(self) -> bool:
        return not self.missing and not self.extra

    @property
    def first(self) -> tuple[float, str, str] | None:
        """The earliest disagreement: (time, text, "missing" or "extra")."""
        found = [(t, text, "missing") for t, text in self.missing] + [(t, text, "extra") for t, text in self.extra]
        return min(found) if found else None

    def describe(self) -> str:
        if self.passed:
            return f"PASS {TOASTS}: {self.compared} toasts agree (same text within ±{self.time_s:g} s)"
        t, text, how = self.first  # type: ignore[misc]
        said = (f"recorded {text!r} at {t:.3f} s, not in the replay within ±{self.time_s:g} s" if how == "missing"
                else f"the replay toasted {text!r} at {t:.3f} s, not in the recording within ±{self.time_s:g} s")
        return f"FAIL {TOASTS}: first divergence: {said} ({len(self.missing)} missing, {len(self.extra)} extra)"


class _Series:
    """One run's samples of a series, for window lookups."""

    def __init__(self, samples: Sequence[tuple[float, Any]]) -> None:
        self.samples = list(samples)
        self.times = [t for t, _ in self.samples]

    def held(self, t: float) -> Any:
        index = bisect.bisect_right(self.times, t) - 1
        return self.samples[index][1] if index >= 0 else (self.samples[0][1] if self.samples else None)

    def window(self, start: float, end: float) -> list[Any]:
        """The value held at ``start`` and every value sampled up to ``end``."""
        first = bisect.bisect_right(self.times, start)
        last = bisect.bisect_right(self.times, end)
        values = [value for _, value in self.samples[first:last]]
        if first > 0:
            values.insert(0, self.samples[first - 1][1])
        return values


def _agrees(value: Any, candidates: list[Any], tolerance: Tolerance, continuous: bool) -> bool:
    if value is None:
        return any(candidate is None for candidate in candidates)
    if _is_number(value):
        numbers = [candidate for candidate in candidates if _is_number(candidate)]
        if not numbers:
            return False
        allowed = tolerance.of(float(value))
        if continuous:
            return min(numbers) - allowed <= value <= max(numbers) + allowed
        return any(abs(candidate - value) <= allowed for candidate in numbers)
    return any(type(candidate) is type(value) and candidate == value for candidate in candidates)


def _passed_through(samples: Sequence[tuple[float, Any]], index: int, theirs: _Series, time_s: float) -> bool:
    """Whether the sample at ``index`` is on its run's way from A to B, which the other run went
    straight from A to B within ``time_s`` of it, too fast for the other run to have seen it."""
    t, value = samples[index]
    first = bisect.bisect_left(theirs.times, t - time_s)
    last = bisect.bisect_right(theirs.times, t + time_s)
    window = theirs.samples[max(0, first - 1):last]
    for (t_a, a), (t_b, b) in zip(window, window[1:]):
        if value in (a, b):
            continue
        before = index
        while before > 0 and samples[before - 1][1] not in (a, b) and samples[before - 1][0] >= t - time_s:
            before -= 1
        after = index
        while after < len(samples) - 1 and samples[after + 1][1] not in (a, b) and samples[after + 1][0] <= t + time_s:
            after += 1
        came_from_a = before > 0 and samples[before - 1][1] == a
        went_to_b = after < len(samples) - 1 and samples[after + 1][1] == b
        spans = a != b or (t_a <= samples[before][0] and samples[after][0] <= t_b)
        if came_from_a and went_to_b and spans and samples[after][0] - samples[before][0] < t_b - t_a:
            return True
    return False


def _divergences(ours: _Series, theirs: _Series, tolerance: Tolerance, continuous: bool, start_s: float,
                 end_s: float, ours_recorded: bool) -> list[Divergence]:
    found = []
    samples = ours.samples
    for index, (t, value) in enumerate(samples):
        if t > end_s:
            break
        if t < start_s:
            continue
        window = theirs.window(t - tolerance.time_s, t + tolerance.time_s)
        if _agrees(value, window, tolerance, continuous):
            continue
        if not continuous and _passed_through(samples, index, theirs, tolerance.time_s):
            continue
        other = theirs.held(t)
        size = abs(float(value) - float(other)) if _is_number(value) and _is_number(other) else None
        found.append(Divergence(t, value, other, size) if ours_recorded else Divergence(t, other, value, size))
    return found


def compare_series(series: str, recorded: Sequence[tuple[float, Any]], replayed: Sequence[tuple[float, Any]],
                   tolerance: Tolerance, end_s: float, start_s: float = 0.0) -> SeriesComparison:
    """Compare one series of two runs from ``start_s`` up to ``end_s`` (see the module docstring)."""
    values = [value for _, value in [*recorded, *replayed] if value is not None]
    numeric = bool(values) and all(_is_number(value) for value in values)
    continuous = numeric and any(isinstance(value, float) for value in values)
    comparison = SeriesComparison(series, tolerance, numeric)
    if not recorded or not replayed:
        comparison.problem = "not in the replay" if recorded else "not in the recording"
        return comparison
    old, new = _Series(recorded), _Series(replayed)
    found = _divergences(old, new, tolerance, continuous, start_s, end_s, True)
    found += _divergences(new, old, tolerance, continuous, start_s, end_s, False)
    comparison.samples = sum(1 for t, _ in [*recorded, *replayed] if start_s <= t <= end_s)
    if found:
        found.sort(key=lambda divergence: divergence.time)
        comparison.first = found[0]
        comparison.count = len(found)
        comparison.last_time = found[-1].time
        sized = [divergence for divergence in found if divergence.size is not None]
        comparison.largest = max(sized, key=lambda divergence: divergence.size or 0.0) if sized else found[0]
    return comparison


def compare_toasts(recorded: Sequence[tuple[float, str]], replayed: Sequence[tuple[float, str]],
                   time_s: float, end_s: float) -> ToastComparison:
    """Each toast of either run must have one of the same text in the other within ``± time_s``."""
    comparison = ToastComparison(time_s)

    def seen_in(others: Sequence[tuple[float, str]], t: float, text: str) -> bool:
        return any(other_text == text and abs(other_t - t) <= time_s for other_t, other_text in others)

    for t, text in recorded:
        if t <= end_s:
            comparison.compared += 1
            (comparison.matched if seen_in(replayed, t, text) else comparison.missing).append((t, text))
    for t, text in replayed:
        if t <= end_s:
            comparison.compared += 1
            if not seen_in(recorded, t, text):
                comparison.extra.append((t, text))
    return comparison


def resolve_series(names: Sequence[str], known: Sequence[str], defaults: Sequence[str]) -> list[str]:
    """``--compare`` resolved: names and patterns (``toasts`` for the toasts) replace the
    defaults; names that all start with ``+`` or ``-`` add to or take from them. A name that
    matches nothing is a :class:`LadderError` listing what there is."""
    every = [*known, TOASTS]
    relative = all(name[:1] in "+-" for name in names)
    chosen = list(defaults) if relative else []
    for name in names:
        sign, pattern = (name[0], name[1:]) if name[:1] in "+-" else ("+", name)
        matches = [series for series in every if fnmatch.fnmatchcase(series, pattern)]
        if not pattern or not matches:
            raise LadderError(f"--compare {name!r}: no such series in the recording "
                              f"(series: {', '.join(every)})")
        if sign == "+":
            chosen += [series for series in matches if series not in chosen]
        else:
            chosen = [series for series in chosen if series not in matches]
    return chosen


def series_kinds(fields: Sequence[Mapping[str, Any]]) -> dict[str, str]:
    """Field name -> kind (upper_io, lower_io, monitor) from a recording's field list."""
    return {item["name"]: item.get("kind", "") for item in fields}
