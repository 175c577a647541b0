"""The richer scenario features run for real on the diff_drive bench: a table's rows each with
its own verdict (from Python, ``ladder bench --scenario`` with its exit code and JUnit, and pytest
items named by row); the after-shutdown check and a refused write failing on a broken cart; a
repeating ramp reaching the drives."""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest

from ladder.scenario import run_scenario, run_scenarios

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SCENARIOS = REPO / "carts" / "scenarios"
BROKEN = HERE / "broken_carts.py"

# Row "fast" asks 1.0 m/s and expects it; row "wrong" asks 0.4 m/s and expects 0.9: it fails.
TABLE = """
[table]
columns = ["speed", "expected"]
rows = [[1.0, 1.0], [0.4, 0.9]]
names = ["fast", "wrong"]

[[step]]
at_s = 0.3
set = { linear_velocity_cmd = "${speed}" }

[[step]]
at_s = 2.0
expect = { field = "linear_velocity", equals = "${expected}", tolerance = 0.05, within_s = 0.5 }
"""


@pytest.mark.timeout(120)
def test_each_row_of_a_table_has_its_own_verdict(write_scenario):
    fast, wrong = run_scenarios(write_scenario(TABLE, duration_s=3))
    assert fast.passed, fast.report()
    assert not wrong.passed
    assert [failure.step for failure in wrong.failures] == [2]
    assert wrong.failures[0].seen == pytest.approx(0.4, abs=0.05)
    assert fast.scenario.name == "test scenario [fast]" and wrong.report().splitlines()[-1].startswith(
        "FAIL test scenario [wrong]")


@pytest.mark.timeout(150)
def test_ladder_bench_prints_each_rows_verdict_and_fails_if_one_row_fails(write_scenario, tmp_path: Path):
    path = write_scenario(TABLE, duration_s=3)
    junit = tmp_path / "report.xml"
    completed = subprocess.run([sys.executable, "-m", "ladder", "bench", "--scenario", str(path), "--junit", str(junit)],
                               cwd=REPO, capture_output=True, text=True, timeout=140)
    out = completed.stdout
    assert completed.returncode == 1, completed.stderr[-2000:]
    assert "PASS test scenario [fast]" in out and "FAIL test scenario [wrong]" in out
    assert "1 of 2 scenarios passed; failed: test scenario [wrong]" in out
    suites = ElementTree.parse(junit).getroot().findall("testsuite")
    assert [suite.get("name") for suite in suites] == ["test scenario [fast]", "test scenario [wrong]"]
    assert [suite.get("failures") for suite in suites] == ["0", "1"]
    rows = [{item.get("name"): item.get("value") for item in suite.iter("property")}["row"] for suite in suites]
    assert rows == ["1: fast", "2: wrong"]
    assert {case.get("classname") for case in suites[1].iter("testcase")} == {"scenario.test_scenario.row2"}


@pytest.mark.timeout(150)
def test_pytest_runs_each_row_as_an_item_named_by_the_row(write_scenario, tmp_path: Path):
    path = write_scenario(TABLE, duration_s=3, name="speeds.scenario.toml")
    completed = subprocess.run(
        [sys.executable, "-m", "pytest", str(path), "-p", "no:cacheprovider", "-rA", "-q", "--rootdir", str(tmp_path)],
        capture_output=True, text=True, timeout=140, cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    out = completed.stdout
    assert completed.returncode == 1, out[-3000:]
    assert "1 failed, 1 passed" in out
    assert "PASSED speeds.scenario.toml::test scenario[fast]" in out
    assert "FAILED speeds.scenario.toml::test scenario[wrong]" in out


@pytest.mark.timeout(120)
def test_the_after_shutdown_check_fails_on_a_cart_that_leaves_its_drives_on():
    result = run_scenario(SCENARIOS / "diff_drive_after_shutdown.scenario.toml",
                          cart=f"{BROKEN}:CartLeavingDrivesOn")
    assert not result.passed
    failed = {failure.expectation.describe(): failure.seen for failure in result.failures}
    assert failed["can:left.enabled == False after shutdown()"] is True
    assert abs(failed["can:right.commanded_velocity == 0 after shutdown()"]) > 500
    assert result.failed_steps == [0]
    assert "failed at after shutdown" in result.lines()[-1]


@pytest.mark.timeout(120)
def test_a_write_meant_to_be_refused_fails_the_step_when_taken():
    result = run_scenario(SCENARIOS / "diff_drive_refused_write.scenario.toml",
                          cart=f"{BROKEN}:CartWithTooWideSpeedCommand")
    assert not result.passed
    (report,) = [report for report in result.steps if report.errors]
    assert report.step.number == 2
    assert report.errors == ["running the step failed: LadderError: the write linear_velocity_cmd = 2.5 was to be "
                             "refused and was taken (linear_velocity_cmd is now 2.5)"]


@pytest.mark.timeout(120)
def test_a_refused_write_is_on_the_timeline_and_a_ramp_reaches_the_drive(write_scenario):
    result = run_scenario(write_scenario("""
        [[step]]
        at_s = 0.2
        every_s = 0.1
        until_s = 1.2
        set = { linear_velocity_cmd = { ramp = [0.1, 0.6] } }
        expect = { field = "linear_velocity", equals = 0.6, tolerance = 0.05, within_s = 2.5 }

        [[step]]
        at_s = 1.5
        set = { linear_velocity_cmd = -2.5 }
        refused = true
        expect = { field = "linear_velocity_cmd", equals = 0.6, throughout_s = 0.5 }
    """, duration_s=4))
    assert result.passed, result.report()
    sets = [event for event in result.timeline.events if event.kind == "set"]
    assert [event.detail["values"]["linear_velocity_cmd"] for event in sets] == pytest.approx(
        [0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6])
    assert all(0.1 * i - 0.05 <= event.time - 0.2 <= 0.1 * i + 0.3 for i, event in enumerate(sets))
    (refusal,) = [event for event in result.timeline.events if event.kind == "refused"]
    assert refusal.step == 2 and refusal.text.startswith("linear_velocity_cmd = -2.5 refused: ")


@pytest.mark.timeout(120)
def test_the_control_exception_scenario_fails_on_a_loop_that_does_not_resume():
    result = run_scenario(SCENARIOS / "diff_drive_control_exception.scenario.toml",
                          cart=f"{BROKEN}:CartWhoseControlDoesNotResume")
    assert not result.passed
    failed = {failure.expectation.describe(): failure for failure in result.failures}
    state = failed["loop:Control.state == 'restarting' throughout 0.9 s, from 0.05 s after the step"]
    assert state.seen == "ended"
    assert "loop Control: restarts == 1, errors == 1 at the end" in failed
    never = failed["loop:Control.iteration <= 5 within 0.1 s, from when loop:Control.restarts == 1 (first at or "
                   "after the step)"]
    assert "never held" in never.reason and "the window never opened" in never.reason
    # the cart it drove is left to the after-shutdown check: shutdown() still stops the drives
    assert all(item.passed for item in result.expectations if item.step == 0)


@pytest.mark.timeout(120)
def test_a_recorded_row_replays_on_its_own_row(write_scenario, tmp_path: Path):
    from ladder.recording import read_recording
    from ladder.replay.runner import plan_replay

    path = write_scenario(TABLE, duration_s=3)
    recording = tmp_path / "row2.mcap"
    run_scenario(path, row=2, record=recording)
    data = read_recording(recording)
    assert data.run["row"] == "2"
    plan = plan_replay(recording)
    # the recording keeps the row's config and writes: the replay needs no table to pick from
    assert plan.config_recorded and plan.scenario_name == "test scenario [wrong]"
    assert [(write.field, write.value) for write in plan.writes] == [("linear_velocity_cmd", 0.4)]
