"""Response checks (when), after-shutdown expectations and a loop's timeline series, judged on
hand-built timelines: each passing and failing, saying what it saw and when."""

from __future__ import annotations

import pytest

from ladder.scenario import Comparison, Condition, Expectation, Timeline, judge

pytestmark = pytest.mark.timeout(30)


def timeline() -> Timeline:
    """Step 1 at 1.0 s. The drive is lost at 2.0 s (a toast at 2.05 s); the speed command is
    zeroed at 2.2 s; low_battery turns true at 3.0 s."""
    line = Timeline(origin=100.0, duration_s=6.0)
    line.step_times[1] = 1.0
    for index in range(61):
        t = round(index * 0.1, 3)
        line.add_sample("can:right.commanded_velocity", t, 600.0 if t < 2.2 else 0.0)
        line.add_sample("low_battery", t, t >= 3.0)
        line.add_sample("loop:Control.state", t, "restarting" if 2.0 <= t < 3.0 else "running")
    line.add_toast(0.5, "drive lost (old)", "error")
    line.add_toast(2.05, "drive lost (left): cart stopped", "error")
    return line


def zero_within(span_s: float, when: Condition | None, after_s: float = 0.0, mode: str = "within") -> Expectation:
    return Expectation(1, 1, "device", "can:right.commanded_velocity", mode, (Comparison("equals", 0),),
                       after_s=after_s, span_s=span_s, when=when)


LOST = Condition("toast", "drive lost \\(left\\)")


def test_the_window_opens_when_the_toast_comes_not_at_the_step():
    result = judge(zero_within(0.2, LOST), timeline())
    assert result.passed, result.reason
    assert result.window == pytest.approx((2.05, 2.25))
    assert result.seen_at_s == pytest.approx(2.2)
    # 0.1 s after the toast is too soon: the zero came 0.15 s after it
    late = judge(zero_within(0.1, LOST), timeline())
    assert not late.passed and "never held from 2.050 to 2.150 s; last 600" in late.reason


def test_a_toast_before_the_step_does_not_open_the_window():
    result = judge(zero_within(0.2, Condition("toast", "drive lost \\(old\\)")), timeline())
    assert not result.passed
    assert result.reason == ("a toast matching 'drive lost \\\\(old\\\\)' never held from 1.000 s to the run's end "
                             "(6.000 s): the window never opened")


def test_a_value_condition_opens_at_its_first_sample_that_holds():
    battery = Condition("value", "low_battery", (Comparison("equals", True),))
    result = judge(zero_within(0.5, battery, mode="throughout"), timeline())
    assert result.passed and result.window == pytest.approx((3.0, 3.5))
    never = Condition("value", "low_battery", (Comparison("equals", "yes"),))
    failed = judge(zero_within(0.5, never), timeline())
    assert not failed.passed and "low_battery == 'yes' never held from 1.000 s" in failed.reason


def test_a_throughout_window_past_the_runs_end_fails_a_within_one_is_judged_to_the_end():
    battery = Condition("value", "low_battery", (Comparison("equals", True),))
    long = judge(zero_within(4.0, battery, mode="throughout"), timeline())
    assert not long.passed and "the window would end at 7.000 s, after the run's end (6.000 s)" in long.reason
    within = judge(zero_within(4.0, battery), timeline())
    assert within.passed and within.window == pytest.approx((3.0, 6.0))


def test_after_s_counts_from_the_condition():
    result = judge(zero_within(0.1, LOST, after_s=0.1), timeline())
    assert result.passed and result.window == pytest.approx((2.15, 2.25))


def test_a_loops_state_series_shows_the_resume_delay():
    restarting = Expectation(1, 1, "loop", "loop:Control.state", "throughout", (Comparison("equals", "restarting"),),
                             after_s=1.05, span_s=0.9)
    assert judge(restarting, timeline()).passed
    too_long = Expectation(1, 1, "loop", "loop:Control.state", "throughout", (Comparison("equals", "restarting"),),
                           after_s=1.05, span_s=1.2)
    result = judge(too_long, timeline())
    assert not result.passed and result.reason.startswith("'running' at 3.000 s")


def after_shutdown(series: str, *comparisons: Comparison) -> Expectation:
    return Expectation(0, 1, "device", series, "after_shutdown", comparisons)


def test_after_shutdown_judges_the_values_shutdown_left():
    line = timeline()
    line.after_shutdown = {"can:left.enabled": False, "can:left.commanded_velocity": 597.0}
    passed = judge(after_shutdown("can:left.enabled", Comparison("equals", False)), line)
    assert passed.passed and passed.reason == "False after shutdown()"
    assert passed.describe() == "after shutdown PASS can:left.enabled == False after shutdown(): False after shutdown()"
    failed = judge(after_shutdown("can:left.commanded_velocity", Comparison("equals", 0)), line)
    assert not failed.passed and failed.seen == 597.0
    missing = judge(after_shutdown("can:right.enabled", Comparison("equals", False)), line)
    assert not missing.passed and missing.reason == "no value of can:right.enabled was read after shutdown()"
    line.after_shutdown_error = "the devices could not be read after shutdown(): DriverError: gone"
    assert judge(after_shutdown("can:right.enabled", Comparison("equals", False)), line).reason.startswith(
        "the devices could not be read")
