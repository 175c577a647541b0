"""Judging expectations on a recorded timeline, after the run (so the evidence is whole).

Each judgement says pass or fail, the value it saw and when:

- ``within``: passes at the first sample in the window where every comparison holds (the value
  holding at the window's start counts, at the start); that value and time are reported. A fail
  reports the last value in the window.
- ``throughout``: passes when every sample in force during the window holds; a fail reports the
  first one that did not, and when.
- ``toast`` within: the first toast matching in the window; a fail lists the toasts it saw there.
- ``no_toast``: the first toast matching in the window is the failure.
- ``loop``: each named statistic of the loop (or of every loop, ``"*"``) at the end of the run;
  with a ``key`` (``state``, ``iteration``, ...), its timeline series, judged as a value is.
- ``when``: the window opens at the first moment at or after the step that the condition holds
  (a value: the first sample meeting it, the one holding at the step counting at the step; a
  toast: the first matching one), ``after_s`` after that; a condition that never holds before the
  run's end fails the expectation, saying so. A ``throughout`` window that would then run past
  the run's end fails (the evidence is not whole); a ``within`` one is judged up to the end.
- after shutdown: each value as the cart's ``shutdown()`` left it (read once it returned).

A window with no sample of its series fails, saying so (a series the run never recorded).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from ladder.scenario.model import Condition, Expectation
from ladder.scenario.timeline import Timeline


@dataclass(frozen=True)
class ExpectationResult:
    """The judgement of one expectation: ``seen`` (the value) at ``seen_at_s``, and why."""

    expectation: Expectation
    passed: bool
    seen: Any
    seen_at_s: float | None
    window: tuple[float, float]
    reason: str

    @property
    def step(self) -> int:
        return self.expectation.step

    def describe(self) -> str:
        """``step 3 PASS/FAIL <expectation>: <what was seen, when>`` (``after shutdown PASS ...``)."""
        verdict = "PASS" if self.passed else "FAIL"
        where = "after shutdown" if self.step == 0 else f"step {self.step}"
        return f"{where} {verdict} {self.expectation.describe()}: {self.reason}"


def shown(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return repr(value)


def _at(t: float | None) -> str:
    return "" if t is None else f" at {t:.3f} s"


def judge(expectation: Expectation, timeline: Timeline) -> ExpectationResult:
    """Judge ``expectation`` on ``timeline``; its step's time is ``timeline.step_times``."""
    if expectation.mode == "after_shutdown":
        return _judge_after_shutdown(expectation, timeline)
    anchor = timeline.step_times.get(expectation.step)
    window = expectation.window(anchor if anchor is not None else 0.0, timeline.duration_s)
    if anchor is None and expectation.mode != "at_end":
        return ExpectationResult(expectation, False, None, None, window, "the step never ran")
    if expectation.when is not None:
        opened = _condition_time(expectation.when, timeline, anchor)
        if opened is None:
            return ExpectationResult(expectation, False, None, None, window,
                                     f"{expectation.when.describe()} never held from {anchor:.3f} s to the "
                                     f"run's end ({timeline.duration_s:.3f} s): the window never opened")
        window = expectation.window(opened, timeline.duration_s)
        start, end = window
        if start > end:
            return ExpectationResult(expectation, False, None, None, window,
                                     f"{expectation.when.describe()} first held at {opened:.3f} s, after the "
                                     f"window's end ({end:.3f} s)")
        if end > timeline.duration_s + 1e-9:
            if expectation.mode == "throughout":
                return ExpectationResult(expectation, False, None, None, window,
                                         f"{expectation.when.describe()} first held at {opened:.3f} s: the window "
                                         f"would end at {end:.3f} s, after the run's end "
                                         f"({timeline.duration_s:.3f} s)")
            window = (start, timeline.duration_s)
    if expectation.subject == "loop" and expectation.mode == "at_end":
        return _judge_loop(expectation, timeline, window)
    if expectation.subject in ("toast", "no_toast"):
        return _judge_toast(expectation, timeline, window)
    return _judge_values(expectation, timeline, window)


def _condition_time(condition: Condition, timeline: Timeline, start: float) -> float | None:
    """When ``condition`` first holds at or after ``start`` (None: never before the run's end)."""
    if condition.subject == "toast":
        toast = timeline.first_toast(condition.series, start, condition.level)
        return None if toast is None or toast.time > timeline.duration_s else toast.time
    for t, value in timeline.samples(condition.series, start, timeline.duration_s):
        if condition.holds(value):
            return t
    return None


def _judge_after_shutdown(expectation: Expectation, timeline: Timeline) -> ExpectationResult:
    window = (timeline.duration_s, timeline.duration_s)
    values = timeline.after_shutdown
    if expectation.series not in values:
        reason = timeline.after_shutdown_error or f"no value of {expectation.series} was read after shutdown()"
        return ExpectationResult(expectation, False, None, None, window, reason)
    value = values[expectation.series]
    return ExpectationResult(expectation, _holds(expectation, value), value, None, window,
                             f"{shown(value)} after shutdown()")


def _holds(expectation: Expectation, value: Any) -> bool:
    return all(comparison.holds(value) for comparison in expectation.comparisons)


def _judge_values(expectation: Expectation, timeline: Timeline, window: tuple[float, float]) -> ExpectationResult:
    start, end = window
    samples = timeline.samples(expectation.series, start, end)
    if not samples:
        return ExpectationResult(expectation, False, None, None, window,
                                 f"no value of {expectation.series} was recorded from {start:.3f} to {end:.3f} s")
    if expectation.mode == "within":
        for t, value in samples:
            if _holds(expectation, value):
                return ExpectationResult(expectation, True, value, t, window, f"{shown(value)}{_at(t)}")
        t, value = samples[-1]
        return ExpectationResult(expectation, False, value, t, window,
                                 f"never held from {start:.3f} to {end:.3f} s; last {shown(value)}{_at(t)}")
    for t, value in samples:
        if not _holds(expectation, value):
            return ExpectationResult(expectation, False, value, t, window,
                                     f"{shown(value)}{_at(t)} (held from {start:.3f} s until then)")
    t, value = samples[-1]
    return ExpectationResult(expectation, True, value, t, window,
                             f"held from {start:.3f} to {end:.3f} s ({len(samples)} samples); last {shown(value)}{_at(t)}")


def _judge_toast(expectation: Expectation, timeline: Timeline, window: tuple[float, float]) -> ExpectationResult:
    start, end = window
    pattern = re.compile(expectation.series)
    toasts = timeline.toasts_between(start, end)
    matching = [toast for toast in toasts if pattern.search(toast.text)
                and (expectation.level is None or toast.level == expectation.level)]
    if expectation.subject == "toast":
        if matching:
            toast = matching[0]
            return ExpectationResult(expectation, True, toast.text, toast.time, window,
                                     f"{toast.text!r}{_at(toast.time)}")
        seen = "; ".join(f"{toast.text!r} at {toast.time:.3f} s" for toast in toasts) or "none"
        return ExpectationResult(expectation, False, None, None, window,
                                 f"no toast matching from {start:.3f} to {end:.3f} s (toasts then: {seen})")
    if matching:
        toast = matching[0]
        return ExpectationResult(expectation, False, toast.text, toast.time, window,
                                 f"{toast.text!r}{_at(toast.time)}")
    return ExpectationResult(expectation, True, None, None, window,
                             f"none from {start:.3f} to {end:.3f} s ({len(toasts)} other toasts)")


def loop_value(statistics: dict[str, Any], key: str) -> Any:
    """A statistic of a loop's ``LoopStats.as_dict()``: a counter, or ``lateness_p99_ms`` etc."""
    for distribution in ("lateness", "duration"):
        if key.startswith(distribution + "_"):
            return statistics[distribution][key[len(distribution) + 1:]]
    return statistics[key]


def _judge_loop(expectation: Expectation, timeline: Timeline, window: tuple[float, float]) -> ExpectationResult:
    loops = timeline.loops if expectation.series == "*" else {
        name: stats for name, stats in timeline.loops.items() if name == expectation.series}
    if not loops:
        return ExpectationResult(expectation, False, None, None, window,
                                 f"no statistics of loop {expectation.series!r} (loops: {', '.join(timeline.loops)})")
    seen = {}
    for name, statistics in loops.items():
        for key, comparison in expectation.loop_checks:
            value = loop_value(statistics, key)
            seen[f"{name}.{key}"] = value
            if not comparison.holds(value):
                return ExpectationResult(expectation, False, value, window[1], window,
                                         f"{name} {key} = {shown(value)} at the end")
    text = ", ".join(f"{name} = {shown(value)}" for name, value in seen.items())
    return ExpectationResult(expectation, True, seen, window[1], window, text)
