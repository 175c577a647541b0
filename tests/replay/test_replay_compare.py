"""Comparing two runs, on series written out by hand: each case's verdict, first divergence and
size are worked out here from the rule (a sample agrees when the other run comes within the
value tolerance of it within ± time_s), not taken from a run of the code."""

from __future__ import annotations

import pytest

from ladder.errors import LadderError
from ladder.replay.compare import (
    Tolerance,
    Tolerances,
    compare_series,
    compare_toasts,
    parse_tolerance,
    read_tolerance_file,
    resolve_series,
)

pytestmark = pytest.mark.timeout(30)
TIGHT = Tolerance(absolute=0.01, relative=0.0, time_s=0.1)


def ramp(start: float, end: float, rate: float, shift_s: float = 0.0, step_s: float = 0.02, until_s: float = 3.0):
    """A value ramping from ``start`` to ``end`` at ``rate`` per s from 1 s (+ shift), sampled every step_s."""
    samples, t = [], 0.0
    while t <= until_s + 1e-9:
        ramped = start + rate * max(0.0, t - 1.0 - shift_s) * (1 if end >= start else -1)
        samples.append((round(t, 6), min(ramped, end) if end >= start else max(ramped, end)))
        t += step_s
    return samples


def test_a_ramp_late_by_less_than_the_time_tolerance_agrees():
    recorded = ramp(0.0, 0.5, 0.8)
    replayed = [(t + 0.003, value) for t, value in ramp(0.0, 0.5, 0.8, shift_s=0.06)]  # 60 ms late, 3 ms phase
    comparison = compare_series("v", recorded, replayed, TIGHT, end_s=3.1)
    assert comparison.passed, comparison.describe()
    assert comparison.samples == len(recorded) + len(replayed)


def test_a_ramp_late_by_more_than_the_time_tolerance_diverges_where_the_gap_first_exceeds_it():
    recorded = ramp(0.0, 0.5, 1.0)
    replayed = ramp(0.0, 0.5, 1.0, shift_s=0.3)
    comparison = compare_series("v", recorded, replayed, TIGHT, end_s=3.0)
    # Recorded v(t) = t - 1; the replay reaches at most t + 0.1 - 1.3 within the window: out by more
    # than 0.01 once t - 1 > t - 1.2 + 0.01, i.e. from the replay's first sample that still
    # reads 0 while the recording climbs past 0.01 + 0: t = 1.02 (recorded 0.02, replay 0.0).
    assert comparison.first is not None
    assert comparison.first.time == pytest.approx(1.02)
    assert comparison.first.recorded == pytest.approx(0.02) and comparison.first.replayed == pytest.approx(0.0)
    assert comparison.first.size == pytest.approx(0.02)
    # Largest: a gap of 0.3 s at slope 1 is 0.3.
    assert comparison.largest is not None and comparison.largest.size == pytest.approx(0.3, abs=0.021)
    # Both reach 0.5 by 1.8 s: nothing diverges after the replay's ramp ends (1.8 s) + 0.1 s.
    assert comparison.last_time is not None and 1.6 <= comparison.last_time <= 1.9


def test_a_limit_not_applied_is_a_divergence_of_its_size():
    recorded = [(t / 50, 0.5 if t < 100 else 0.3) for t in range(200)]
    replayed = [(t / 50 + 0.007, 0.5) for t in range(200)]
    comparison = compare_series("linear_velocity", recorded, replayed, Tolerance(0.02, 0.05, 0.5), end_s=4.0)
    # Recorded 0.3 from 2.0 s: the replay is 0.5 throughout; 0.3 is out of [0.5 - (0.02 + 0.015)] once the
    # window [t - 0.5, t + 0.5] holds no replayed 0.3: at once, 2.0 s.
    assert not comparison.passed
    assert comparison.first is not None and comparison.first.time == pytest.approx(2.0)
    assert (comparison.first.recorded, comparison.first.replayed) == (0.3, 0.5)
    assert comparison.first.size == pytest.approx(0.2)
    assert "FAIL linear_velocity: first divergence at 2.000 s: recorded 0.3, replay 0.5 (differ by 0.2)" \
        in comparison.describe()


def test_relative_tolerance_scales_with_the_value():
    recorded = [(t / 10, 600.0) for t in range(30)]
    replayed = [(t / 10, 620.0) for t in range(30)]  # 3.3 % off
    assert compare_series("rpm", recorded, replayed, Tolerance(0.0, 0.05, 0.1), 3.0).passed
    assert not compare_series("rpm", recorded, replayed, Tolerance(0.0, 0.02, 0.1), 3.0).passed


def test_discrete_values_must_be_equal_and_a_transition_sampled_mid_way_agrees():
    recorded = [(0.0, 6), (0.1, 7), (0.2, 15), (0.3, 15), (0.4, 15)]
    replayed = [(0.0, 6), (0.1, 6), (0.2, 15), (0.3, 15), (0.4, 15)]  # passed 7 between two samples
    assert compare_series("controlword", recorded, replayed, TIGHT, 0.4).passed
    wrong = [(0.0, 6), (0.1, 6), (0.2, 14), (0.3, 14), (0.4, 14)]
    comparison = compare_series("controlword", recorded, wrong, TIGHT, 0.4)
    # 7 is no longer on the replay's way (6 -> 14): the recording's 7 at 0.1 s is the first divergence.
    assert comparison.first is not None and comparison.first.time == pytest.approx(0.1)
    assert (comparison.first.recorded, comparison.first.replayed, comparison.first.size) == (7, 6, 1)
    assert comparison.last_time == pytest.approx(0.4) and comparison.largest.size == 1
    # Several states passed through within 40 ms, sampled by one run at 50 Hz, the other at 10 Hz.
    fast = [(0.0, 0), (0.02, 0), (0.04, 6), (0.06, 7), (0.08, 15), (0.1, 15), (0.3, 15)]
    slow = [(0.0, 0), (0.1, 15), (0.2, 15), (0.3, 15)]
    assert compare_series("controlword", fast, slow, Tolerance(0, 0, 0.5), 0.3).passed
    # A state that lasted longer than the other run's gap between samples would have been seen: stuck.
    stuck = [(0.0, 0), (0.02, 0), (0.04, 6), (0.06, 7), (0.2, 7), (0.22, 15), (0.3, 15)]
    comparison = compare_series("controlword", stuck, slow, Tolerance(0, 0, 0.5), 0.3)
    assert comparison.first is not None and comparison.first.time == pytest.approx(0.04)


def test_text_booleans_and_unknown_are_compared_as_they_are():
    recorded = [(0.0, ""), (1.0, "drive lost: left offline"), (2.0, "")]
    assert compare_series("stop_reason", recorded, [(0.05, ""), (1.08, "drive lost: left offline"), (2.02, "")],
                          TIGHT, 2.0).passed
    other = compare_series("stop_reason", recorded, [(0.0, ""), (1.0, "drive lost: right offline"), (2.0, "")],
                           TIGHT, 2.0)
    assert other.first is not None and other.first.time == 1.0 and other.first.size is None
    assert compare_series("low", [(0.0, False), (1.0, True)], [(0.0, False), (1.0, 1)], TIGHT, 1.0).first.time == 1.0
    unknown = compare_series("v", [(0.0, 0.1), (1.0, None)], [(0.0, 0.1), (1.0, 0.0)], TIGHT, 1.0)
    assert unknown.first is not None and unknown.first.time == 1.0  # unknown is not zero


def test_samples_before_the_start_and_after_the_end_are_not_judged():
    recorded = [(0.0, 0.0), (0.02, 80.0), (1.0, 80.0), (2.0, 10.0)]
    replayed = [(0.01, 80.0), (1.0, 80.0), (2.0, 80.0)]
    assert compare_series("soc", recorded, replayed, TIGHT, end_s=1.5, start_s=0.015).passed
    assert not compare_series("soc", recorded, replayed, TIGHT, end_s=1.5).passed


def test_a_series_only_one_run_has_fails_saying_so():
    assert compare_series("x", [(0.0, 1.0)], [], TIGHT, 1.0).problem == "not in the replay"


def test_toasts_match_by_text_within_the_time_tolerance_both_ways():
    recorded = [(1.0, "battery low (15 %): speed limited"), (3.0, "battery recovered (35 %): full speed")]
    replayed = [(1.3, "battery low (15 %): speed limited"), (2.0, "drive lost (left): cart stopped")]
    comparison = compare_toasts(recorded, replayed, time_s=0.5, end_s=5.0)
    assert comparison.missing == [(3.0, "battery recovered (35 %): full speed")]
    assert comparison.extra == [(2.0, "drive lost (left): cart stopped")]
    assert comparison.first == (2.0, "drive lost (left): cart stopped", "extra")
    assert compare_toasts(recorded[:1], replayed[:1], 0.5, 5.0).passed
    assert not compare_toasts(recorded[:1], replayed[:1], 0.2, 5.0).passed


@pytest.mark.parametrize(("text", "expected"), [
    ("linear_velocity=0.05", ("linear_velocity", {"absolute": 0.05})),
    ("v=5%", ("v", {"relative": 0.05})),
    ("v=0.3s", ("v", {"time_s": 0.3})),
    ("can:*.commanded_velocity=absolute=1,relative=2%,time_s=0.25",
     ("can:*.commanded_velocity", {"absolute": 1.0, "relative": 0.02, "time_s": 0.25})),
    ("toasts=time_s=1", ("toasts", {"time_s": 1.0})),
])
def test_tolerance_specs(text, expected):
    assert parse_tolerance(text) == expected


@pytest.mark.parametrize(("text", "message"), [
    ("linear_velocity", "--tolerance 'linear_velocity': expected SERIES=SPEC"),
    ("v=fast", "--tolerance 'v=fast': absolute: expected a number, got 'fast'"),
    ("v=-1", "--tolerance 'v=-1': absolute: expected a number of at least 0, got '-1'"),
    ("v=nan", "absolute: expected a number of at least 0, got 'nan'"),
    ("v=speed=3", "--tolerance 'v=speed=3': 'speed': no such tolerance (keys: absolute, relative, time_s)"),
])
def test_bad_tolerance_specs_name_what_is_wrong(text, message):
    with pytest.raises(LadderError) as error:
        parse_tolerance(text)
    assert message in str(error.value)


def test_tolerances_apply_in_order_key_by_key():
    tolerances = Tolerances([("*", {"time_s": 0.2}), ("linear_velocity", {"absolute": 0.1})])
    assert tolerances.for_series("linear_velocity") == Tolerance(0.1, Tolerance().relative, 0.2)
    assert tolerances.for_series("other") == Tolerance(time_s=0.2)


def test_a_tolerance_file(tmp_path):
    path = tmp_path / "tolerances.toml"
    path.write_text('[tolerance]\n"*" = { time_s = 0.3 }\nlinear_velocity = { absolute = 0.05, relative = 0 }\n')
    assert read_tolerance_file(path) == [("*", {"time_s": 0.3}), ("linear_velocity", {"absolute": 0.05,
                                                                                       "relative": 0.0})]
    path.write_text("[tolerance]\nlinear_velocity = { absolut = 0.05 }\n")
    with pytest.raises(LadderError, match=r"tolerances.toml: tolerance.linear_velocity: absolut: unknown key"):
        read_tolerance_file(path)


def test_compare_names_replace_or_adjust_the_defaults():
    known = ["linear_velocity", "stop_reason", "can:left.commanded_velocity", "can:right.commanded_velocity"]
    defaults = ["linear_velocity", "toasts"]
    assert resolve_series(["stop_reason", "can:*"], known, defaults) == [
        "stop_reason", "can:left.commanded_velocity", "can:right.commanded_velocity"]
    assert resolve_series(["+stop_reason", "-toasts"], known, defaults) == ["linear_velocity", "stop_reason"]
    with pytest.raises(LadderError, match=r"--compare 'stop_reasn': no such series in the recording"):
        resolve_series(["stop_reasn"], known, defaults)


def test_a_spike_only_the_replay_has_is_found_with_both_values():
    recorded = [(t / 50, 0.5) for t in range(100)]
    replayed = [(t / 50, 0.9 if 60 <= t < 63 else 0.5) for t in range(100)]
    comparison = compare_series("v", recorded, replayed, Tolerance(0.02, 0.0, 0.2), end_s=2.0)
    assert comparison.first is not None and comparison.first.time == pytest.approx(1.2)
    assert (comparison.first.recorded, comparison.first.replayed) == (0.5, 0.9)
    assert comparison.count == 3 and comparison.last_time == pytest.approx(1.24)


def test_floats_are_continuous_between_samples():
    sparse = [(0.0, 0.0), (0.1, 1.0), (0.2, 1.0)]
    dense = [(0.0, 0.0), (0.05, 0.5), (0.1, 1.0), (0.2, 1.0)]  # half way up a ramp sampled at 10 Hz
    assert compare_series("v", sparse, dense, Tolerance(0.01, 0.0, 0.06), 0.2).passed
    beside = [(0.0, 0.0), (0.05, 1.5), (0.1, 1.0), (0.2, 1.0)]  # above both of the other run's values
    overshoot = compare_series("v", sparse, beside, Tolerance(0.01, 0.0, 0.06), 0.2)
    assert overshoot.first is not None and overshoot.first.time == pytest.approx(0.05)


def test_a_glitch_shorter_than_the_sampling_is_no_evidence_but_a_longer_one_is():
    recorded = [(0.0, 1), (0.02, 1), (0.04, 0), (0.06, 1), (0.08, 1)]  # 0 for less than 40 ms
    replayed = [(0.01, 1), (0.03, 1), (0.05, 1), (0.07, 1), (0.09, 1)]
    assert compare_series("controlword", recorded, replayed, Tolerance(0, 0, 0.5), 0.1).passed
    longer = [(0.0, 1), (0.02, 0), (0.04, 0), (0.06, 0), (0.08, 1)]  # 0 for 40 ms and more: the replay would see it
    comparison = compare_series("controlword", longer, replayed, Tolerance(0, 0, 0.5), 0.1)
    assert comparison.first is not None and comparison.first.time == pytest.approx(0.02)
