"""Expectations judged on hand-built timelines: within, throughout (invariants), toast,
no_toast and loop statistics, each passing and failing, each reporting the value it saw and when."""

from __future__ import annotations

import pytest

from ladder.scenario import Comparison, Expectation, Timeline, judge


def timeline(duration_s: float = 10.0, step_times: dict[int, float] | None = None) -> Timeline:
    line = Timeline(origin=100.0, duration_s=duration_s)
    line.step_times.update({1: 2.0} if step_times is None else step_times)
    return line


def speed_series(line: Timeline) -> None:
    """linear_velocity: 0.5 until 2.4 s, then 0.2 at 2.6 s, 0.0 from 2.8 s on; one sample a 0.2 s."""
    for index in range(51):
        t = index * 0.2
        value = 0.5 if t < 2.5 else 0.2 if t < 2.7 else 0.0
        line.add_sample("linear_velocity", round(t, 3), value)


def value_expectation(mode: str, span_s: float, *comparisons: Comparison, after_s: float = 0.0,
                      series: str = "linear_velocity") -> Expectation:
    return Expectation(1, 1, "field", series, mode, tuple(comparisons), after_s=after_s, span_s=span_s)


def test_within_passes_at_the_first_sample_that_holds_and_reports_it():
    line = timeline()
    speed_series(line)
    result = judge(value_expectation("within", 1.0, Comparison("equals", 0, 0.01)), line)
    assert result.passed
    assert (result.seen, result.seen_at_s) == (0.0, pytest.approx(2.8))
    assert result.window == (2.0, 3.0)


def test_within_fails_when_it_never_holds_and_reports_the_last_value_in_the_window():
    line = timeline()
    speed_series(line)
    result = judge(value_expectation("within", 0.5, Comparison("equals", 0, 0.01)), line)
    assert not result.passed
    assert (result.seen, result.seen_at_s) == (0.5, pytest.approx(2.4))
    assert "never held from 2.000 to 2.500 s" in result.reason


def test_within_counts_the_value_holding_at_the_window_start():
    line = timeline(step_times={1: 5.05})
    speed_series(line)
    result = judge(value_expectation("within", 0.01, Comparison("equals", 0)), line)
    assert result.passed and result.seen_at_s == pytest.approx(5.05)


def test_throughout_passes_when_every_sample_holds():
    line = timeline(step_times={1: 3.0})
    speed_series(line)
    result = judge(value_expectation("throughout", 4.0, Comparison("equals", 0, 0.001)), line)
    assert result.passed and result.window == (3.0, 7.0)
    assert "held from 3.000 to 7.000 s" in result.reason


def test_throughout_fails_at_the_first_violation_and_says_when():
    line = timeline()
    speed_series(line)
    result = judge(value_expectation("throughout", 2.0, Comparison("at_least", 0.3)), line)
    assert not result.passed
    assert (result.seen, result.seen_at_s) == (0.2, pytest.approx(2.6))
    assert "0.2 at 2.600 s" in result.reason


def test_an_invariant_over_an_interval_from_after_s():
    """From 3 s to 8 s (after_s 1 from a step at 2 s) the value is never non-zero."""
    line = timeline()
    speed_series(line)
    passed = judge(value_expectation("throughout", 5.0, Comparison("equals", 0), after_s=1.0), line)
    assert passed.passed and passed.window == (3.0, 8.0)
    line.add_sample("right", 0.0, 0.0)
    line.add_sample("right", 6.0, 12.5)  # a command that should not be there
    line.add_sample("right", 6.2, 0.0)
    failed = judge(value_expectation("throughout", 5.0, Comparison("equals", 0), after_s=1.0, series="right"), line)
    assert not failed.passed and (failed.seen, failed.seen_at_s) == (12.5, 6.0)


def test_a_series_never_recorded_fails_saying_so():
    result = judge(value_expectation("within", 1.0, Comparison("equals", 0)), timeline())
    assert not result.passed and "no value of linear_velocity was recorded" in result.reason


def test_comparisons_hold_for_their_own_types_only():
    assert Comparison("equals", True).holds(True) and not Comparison("equals", True).holds(1)
    assert Comparison("equals", 0, 0.05).holds(0.04) and not Comparison("equals", 0, 0.05).holds(0.06)
    assert Comparison("matches", "left fault").holds("drive lost: left fault")
    assert not Comparison("at_most", 5).holds("4")
    assert Comparison("not_equals", "FAULT").holds("OPERATION_ENABLED")
    assert Comparison("below", 1).holds(0.5) and not Comparison("above", 1).holds(1)


def toast_timeline() -> Timeline:
    line = timeline(step_times={1: 2.0})
    line.add_toast(1.0, "heartbeats healthy again")
    line.add_toast(2.3, "drive lost (left): cart stopped", "error")
    line.add_toast(6.0, "all drives back: driving on")
    return line


def test_a_toast_within_a_window_passes_with_its_text_and_time():
    result = judge(Expectation(1, 1, "toast", r"drive lost \(left\)", "within", span_s=0.7), toast_timeline())
    assert result.passed and result.seen == "drive lost (left): cart stopped" and result.seen_at_s == 2.3


def test_a_toast_outside_its_window_or_at_another_level_fails_listing_what_came():
    late = judge(Expectation(1, 1, "toast", "all drives back", "within", span_s=1.0), toast_timeline())
    assert not late.passed and "drive lost (left): cart stopped" in late.reason
    level = judge(Expectation(1, 1, "toast", "drive lost", "within", span_s=1.0, level="warning"), toast_timeline())
    assert not level.passed


def test_no_toast_fails_on_the_first_match_and_passes_on_none():
    line = toast_timeline()
    failed = judge(Expectation(1, 1, "no_toast", "drive lost", "throughout"), line)
    assert not failed.passed and failed.seen_at_s == 2.3 and failed.window == (2.0, 10.0)
    passed = judge(Expectation(1, 1, "no_toast", "Ladder broken", "throughout"), line)
    assert passed.passed


def loop_timeline() -> Timeline:
    line = timeline()
    base = {"restarts": 0, "errors": 0, "ticks": 500, "state": "running",
            "lateness": {"p50_ms": 0.2, "p95_ms": 0.9, "p99_ms": 3.5, "max_ms": 9.0, "mean_ms": 0.3},
            "duration": {"p50_ms": 0.1, "p95_ms": 0.2, "p99_ms": 0.4, "max_ms": 1.0, "mean_ms": 0.1}}
    line.loops = {"Control": base, "Battery": {**base, "restarts": 2}}
    return line


def test_loop_statistics_at_the_end_of_the_run():
    line = loop_timeline()
    passed = judge(Expectation(1, 1, "loop", "Control", "at_end", loop_checks=(
        ("restarts", Comparison("equals", 0)), ("lateness_p99_ms", Comparison("at_most", 5)))), line)
    assert passed.passed and passed.seen == {"Control.restarts": 0, "Control.lateness_p99_ms": 3.5}
    assert passed.seen_at_s == 10.0
    tight = judge(Expectation(1, 1, "loop", "Control", "at_end", loop_checks=(
        ("lateness_p99_ms", Comparison("at_most", 2)),)), line)
    assert not tight.passed and tight.seen == 3.5 and "Control lateness_p99_ms = 3.5" in tight.reason


def test_every_loop_with_a_star_fails_on_the_first_that_breaks_it():
    result = judge(Expectation(1, 1, "loop", "*", "at_end", loop_checks=(("restarts", Comparison("equals", 0)),)),
                   loop_timeline())
    assert not result.passed and result.seen == 2 and "Battery restarts = 2" in result.reason


def test_an_expectation_of_a_step_that_never_ran_fails():
    result = judge(value_expectation("within", 1.0, Comparison("equals", 0)), timeline(step_times={}))
    assert not result.passed and result.reason == "the step never ran"


def test_unknown_is_a_value_of_its_own_not_zero():
    """``equals = "unknown"``: a lower IO field whose device is lost reads None."""
    from ladder.scenario.model import UNKNOWN_VALUE

    unknown, known = Comparison("equals", UNKNOWN_VALUE), Comparison("not_equals", UNKNOWN_VALUE)
    assert unknown.holds(None) and not known.holds(None)
    for value in (0, 0.0, False, "", "unknown"):
        assert not unknown.holds(value) and known.holds(value)
    for operator in ("equals", "at_most", "at_least", "below", "above"):
        assert not Comparison(operator, 0).holds(None)  # an unknown speed is not a speed of zero
    assert Comparison("not_equals", 0).holds(None)
    assert unknown.describe() == "== unknown"


def test_a_series_unknown_for_a_while_is_judged_on_its_samples():
    line = timeline()
    for index, value in enumerate([0.5, 0.5, None, None, None, 0.0, 0.0]):
        line.add_sample("linear_velocity", 1.8 + index * 0.2, value)
    from ladder.scenario.model import UNKNOWN_VALUE

    became_unknown = judge(value_expectation("within", 1.0, Comparison("equals", UNKNOWN_VALUE)), line)
    assert became_unknown.passed and became_unknown.seen_at_s == pytest.approx(2.2)
    zero_throughout = judge(value_expectation("throughout", 1.0, Comparison("equals", 0, 0.01), after_s=0.3), line)
    assert not zero_throughout.passed and zero_throughout.seen is None  # unknown from 2.2 s: not zero
