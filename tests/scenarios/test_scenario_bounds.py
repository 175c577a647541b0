"""Only what ran can pass: bounds on every time and count, drawn values checked as literal ones,
one bad file one failed item, and a stop by signal judged on what ran.

Each case was seen against ec288e5: a step at exactly ``duration_s`` ("step 1 due at 2 s, never
ran") passed in 1 of 2 runs; 10^6 steps took 58 s and 1.18 GB to load and passed with 999,603 of
them never run; ``at_s = { between = [-5, -4] }`` ran, ``[nan, nan]`` gave ``nan s``, a negative
drawn ``for_s`` made a fault that never ended and passed, ``choice = ["abc"]`` was a ValueError
traceback; ``duration_s = 1e300`` ran until killed, ``sample_ms = 1e300`` killed two threads and
passed, ``duration_s = inf`` aborted the whole pytest session (INTERNALERROR); a deep
``[config.k0...]`` nesting was a RecursionError traceback, a non-UTF-8 file a 1005-line one;
SIGINT during ``ladder bench --scenario`` was a KeyboardInterrupt traceback with no verdict and no
JUnit file, SIGTERM killed it with a 0-byte recording and no shutdown().
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest

from ladder.scenario import ScenarioError, load_scenario, run_scenario
from ladder.scenario.model import MAX_SCENARIO_BYTES, MAX_STEPS

REPO = Path(__file__).resolve().parents[2]


def refused(write_scenario, body: str, **head) -> str:
    path = write_scenario(body, **head)
    began = time.monotonic()
    with pytest.raises(ScenarioError) as caught:
        load_scenario(path)
    assert time.monotonic() - began < 10.0, "refused at once, not after reading it all"
    message = str(caught.value)
    assert message.startswith(str(path)) and "\n" not in message, message
    return message


def test_a_step_at_the_runs_end_is_refused_it_would_not_run(write_scenario):
    message = refused(write_scenario, """
        [[step]]
        at_s = 2
        expect = { toast = "x" }
    """, duration_s=2)
    assert "step 1.at_s: 2 s is not before the run's end (duration_s 2): the step would not run" in message


def test_too_many_steps_and_too_big_a_file_are_refused(write_scenario, tmp_path: Path):
    step = '[[step]]\nat_s = 1\nexpect = { toast = "x" }\n'
    message = refused(write_scenario, step * (MAX_STEPS + 1))
    assert f"step: {MAX_STEPS + 1} steps: a scenario has at most {MAX_STEPS}" in message
    big = write_scenario(step + "# " + "x" * MAX_SCENARIO_BYTES + "\n")
    with pytest.raises(ScenarioError, match=f"bytes: a scenario file is at most {MAX_SCENARIO_BYTES} bytes"):
        load_scenario(big)


@pytest.mark.parametrize("at_s, problem", [
    ("{ between = [-5, -4] }", "step 1.at_s: must be at least 0, got -"),
    ("{ between = [nan, nan] }", "step 1.at_s.between: expected [low, high] with low <= high, got [nan, nan]"),
    ("{ between = [1, inf] }", "step 1.at_s.between: expected [low, high] with low <= high"),
    ('{ choice = ["abc"] }', "step 1.at_s: expected a number, got 'abc' (drawn from {'choice': ['abc']})"),
    ("{ choice = [99] }", "step 1.at_s: 99 s is not before the run's end"),
])
def test_a_drawn_time_is_checked_as_a_written_one(write_scenario, at_s: str, problem: str):
    message = refused(write_scenario, f"""
        [[step]]
        at_s = {at_s}
        expect = {{ toast = "x" }}
    """)
    assert problem in message, message


def test_a_drawn_fault_length_is_checked_as_a_written_one(write_scenario):
    message = refused(write_scenario, """
        [[step]]
        at_s = 1
        fault = { simulator = "can", device = "left", kind = "heartbeat_stop", for_s = { between = [-2, -1] } }
    """)
    assert "step 1.fault.for_s: must be above 0, got -" in message and "(drawn from" in message


@pytest.mark.parametrize("head, problem", [
    ({"duration_s": "1e300"}, "scenario.duration_s: must be at most 86400, got 1e+300"),
    ({"duration_s": "inf"}, "scenario.duration_s: expected a number, got inf"),
    ({"extra_head": "sample_ms = 1e300\n"}, "scenario.sample_ms: must be at most 10000, got 1e+300"),
    ({"extra_head": "sample_ms = 0.01\n"}, "scenario.sample_ms: must be at least 1, got 0.01"),
])
def test_every_time_has_bounds(write_scenario, head: dict, problem: str):
    message = refused(write_scenario, """
        [[step]]
        at_s = 1
        expect = { toast = "x", within_s = 1e300 }
    """ if "sample_ms" not in head.get("extra_head", "") else """
        [[step]]
        at_s = 1
        expect = { toast = "x" }
    """, **head)
    assert problem in message, message


def test_an_expectations_window_has_bounds(write_scenario):
    message = refused(write_scenario, """
        [[step]]
        at_s = 1
        expect = { toast = "x", within_s = 1e300 }
    """)
    assert "step 1.expect.within_s: must be at most 86400, got 1e+300" in message


def test_a_deep_config_nesting_and_a_non_utf8_file_are_one_line_each(write_scenario, tmp_path: Path):
    deep = "[config." + ".".join(f"k{index}" for index in range(3000)) + "]\nx = 1\n"
    message = refused(write_scenario, deep + '[[step]]\nat_s = 1\nexpect = { toast = "x" }\n')
    assert "nest too deep" in message or "too deep" in message, message
    latin = tmp_path / "latin.scenario.toml"
    latin.write_bytes('[scenario]\nname = "caf\u00e9"\n'.encode("latin-1"))
    with pytest.raises(ScenarioError) as caught:
        load_scenario(latin)
    assert str(caught.value).startswith(str(latin)) and "\n" not in str(caught.value), caught.value


@pytest.mark.timeout(120)
def test_one_bad_scenario_file_is_one_failed_item_and_the_session_goes_on(write_scenario, tmp_path: Path):
    good = '[[step]]\nat_s = 0.5\nexpect = { loop = "*", restarts = 0 }\n'
    write_scenario(good, name="a_inf.scenario.toml", duration_s="inf")
    (tmp_path / "b_latin.scenario.toml").write_bytes('[scenario]\nname = "caf\u00e9"\n'.encode("latin-1"))
    write_scenario(good, name="c_good.scenario.toml", duration_s=1)
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", "-p", "no:xdist", str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=110,
    )
    output = result.stdout + result.stderr
    assert "INTERNALERROR" not in output and result.returncode == 1, output[-3000:]
    assert "2 failed, 1 passed" in output, output[-3000:]
    assert "expected a number, got inf" in output
    assert "Traceback" not in output, output[-3000:]


@pytest.mark.timeout(120)
def test_a_stopped_run_is_judged_on_what_ran_and_does_not_pass(write_scenario):
    path = write_scenario("""
        [[step]]
        at_s = 0.5
        set = { linear_velocity_cmd = 0.2 }
        [[step]]
        at_s = 4
        expect = { loop = "*", restarts = 0 }
    """, duration_s=5)
    stop = threading.Event()
    threading.Timer(2.0, stop.set).start()
    result = run_scenario(path, stop=stop)
    assert result.interrupted and not result.passed
    assert [report.step.number for report in result.not_run] == [2]
    assert result.steps[0].ran_at_s is not None
    report = result.report()
    assert "INTERRUPTED" in report and "NOT RUN: step 2" in report and "FAIL (interrupted)" in report, report
    assert result.wall_s < 4.5, "the run ended at the stop, not at its end"


@pytest.mark.timeout(120)
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_the_scenario_as_ladder_run_stops_and_it_does_not_pass(write_scenario, tmp_path: Path, signum):
    path = write_scenario("""
        [[step]]
        at_s = 0.5
        set = { linear_velocity_cmd = 0.2 }
        [[step]]
        at_s = 8
        expect = { loop = "*", restarts = 0 }
    """, duration_s=10)
    junit, record = tmp_path / "junit.xml", tmp_path / "run.mcap"
    # A session of its own: a group signal reaches the bench and the simulators' process alike.
    bench = subprocess.Popen(
        [sys.executable, "-m", "ladder", "--log-level", "info", "bench", "--scenario", str(path),
         "--junit", str(junit), "--record", str(record)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )
    time.sleep(4.0)  # the scenario runs for a while: the signal comes at a time of our choosing
    os.killpg(bench.pid, signum)
    stdout, stderr = bench.communicate(timeout=60)
    assert bench.returncode == 1, (stdout[-2000:], stderr[-3000:])
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr[-3000:]
    assert "INTERRUPTED" in stdout and "NOT RUN: step 2" in stdout and "FAIL (interrupted)" in stdout, stdout
    assert "cart DiffDriveCart: shutdown()" in stderr, "the cart was stopped as ladder run stops it"
    cases = ElementTree.parse(junit).getroot().iter("failure")
    assert {"Interrupted", "StepNotRun"} <= {case.get("type") for case in cases}
    assert record.stat().st_size > 1000
    plot = subprocess.run([sys.executable, "-m", "ladder", "plot", str(record), "-o", str(tmp_path / "run.png")],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert plot.returncode == 0 and "Traceback" not in plot.stderr, plot.stderr[-2000:]
