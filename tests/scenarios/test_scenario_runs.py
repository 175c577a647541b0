"""Scenarios run for real: one meant to fail fails at the step it should, with the expectation
named, from Python, from ``ladder bench --scenario`` (exit code, verdict lines, JUnit XML, the
timeline picture) and from pytest through the plugin; the heartbeat scenario fails on a cart
whose loss handling is taken out."""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest

from ladder.scenario import run_scenario

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
MEANT_TO_FAIL = HERE / "meant_to_fail.toml"
HEARTBEAT = REPO / "carts" / "scenarios" / "diff_drive_heartbeat_lost.scenario.toml"
BROKEN_CART = f"{HERE / 'broken_carts.py'}:CartWithoutLossHandling"


def ladder(*arguments: str, timeout: float = 90.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ladder", *arguments], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.timeout(90)
def test_the_scenario_meant_to_fail_fails_at_step_2_naming_the_expectation():
    result = run_scenario(MEANT_TO_FAIL)
    assert not result.passed
    assert result.failed_steps == [2]
    (failure,) = result.failures
    assert failure.expectation.series == "linear_velocity" and failure.step == 2
    assert failure.seen == pytest.approx(0.5, abs=0.05) and 1.5 <= failure.seen_at_s <= 2.5
    assert failure.describe().startswith("step 2 FAIL linear_velocity == 1 ± 0.05 within 1 s: never held")
    # 2 of its own and the 4 after-shutdown checks of the two drives (which hold)
    assert result.lines()[-1].startswith("FAIL meant to fail at step 2 (5/6 expectations held, failed at step 2;")


@pytest.mark.timeout(120)
def test_ladder_bench_scenario_exit_code_verdicts_junit_and_picture(tmp_path: Path):
    junit, picture = tmp_path / "report.xml", tmp_path / "timeline.png"
    completed = ladder("bench", "--scenario", str(MEANT_TO_FAIL), "--junit", str(junit), "--plot", str(picture),
                       "--seed", "4242")
    assert completed.returncode == 1, completed.stderr[-2000:]
    out = completed.stdout
    assert "step 1 at 0.3" in out and "set linear_velocity_cmd = 0.5" in out
    assert "step 2 FAIL linear_velocity == 1 ± 0.05 within 1 s: never held from 1.5" in out
    assert "step 3 PASS no toast matching 'Ladder broken'" in out
    assert "FAIL meant to fail at step 2" in out and "seed 4242" in out
    root = ElementTree.parse(junit).getroot()
    assert (root.tag, root.get("tests"), root.get("failures"), root.get("errors")) == ("testsuites", "6", "1", "0")
    suite = root.find("testsuite")
    assert suite is not None and suite.get("name") == "meant to fail at step 2"
    properties = {item.get("name"): item.get("value") for item in suite.iter("property")}
    assert properties["seed"] == "4242" and properties["cart"] == "DiffDriveCart"
    cases = {case.get("name"): case for case in suite.iter("testcase")}
    failed = cases["step 2: linear_velocity == 1 ± 0.05 within 1 s"]
    assert failed.find("failure") is not None and "never held" in failed.find("failure").get("message")
    assert cases["step 3: no toast matching 'Ladder broken' throughout, to the end of the run"].find("failure") is None
    assert cases["after shutdown: can:left.enabled == False after shutdown()"].find("failure") is None
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and picture.stat().st_size > 20_000


def test_a_bad_scenario_file_exits_2_naming_file_step_and_key_and_runs_nothing(tmp_path: Path):
    bad = tmp_path / "bad.scenario.toml"
    bad.write_text(MEANT_TO_FAIL.read_text().replace('config = "../../carts', f'config = "{REPO}/carts')
                   + '\n[[step]]\nat_s = 1\nfault = { simulator = "can", device = "left", kind = "explode" }\n')
    completed = ladder("bench", "--scenario", str(MEANT_TO_FAIL), str(bad), timeout=60)
    assert completed.returncode == 2
    assert f"{bad}: step 4.fault: kind: can:left (a canopen drive) has no fault 'explode' (faults: " in completed.stderr
    assert "running" not in completed.stdout  # checked before any ran


def test_plot_without_matplotlib_is_a_clear_error(monkeypatch, capsys, tmp_path: Path):
    from ladder import cli

    root = logging.getLogger()
    handlers, level, interval = list(root.handlers), root.level, sys.getswitchinterval()
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now raises ImportError
    try:
        code = cli.main(["bench", "--scenario", str(MEANT_TO_FAIL), "--plot", str(tmp_path / "x.png")])
    finally:  # main() set up the command's logging: give the test run its own back
        root.handlers[:] = handlers
        root.setLevel(level)
        sys.setswitchinterval(interval)
    assert code == 2
    assert "--plot needs matplotlib, which is not installed: pip install 'ladder[plot]'" in capsys.readouterr().err


@pytest.mark.timeout(120)
def test_pytest_collects_scenario_files_and_reports_the_failed_expectations(tmp_path: Path):
    collected = tmp_path / "meant_to_fail.scenario.toml"
    shutil.copy(MEANT_TO_FAIL, collected)
    collected.write_text(collected.read_text().replace('config = "../../carts', f'config = "{REPO}/carts'))
    (tmp_path / "not_a_scenario.toml").write_text("[scenario]\n")
    completed = subprocess.run(
        [sys.executable, "-m", "pytest", str(tmp_path), "-p", "no:cacheprovider", "-q", "--rootdir", str(tmp_path),
         "--scenario-seed", "77", "--scenario-plot", str(tmp_path / "pictures")],
        capture_output=True, text=True, timeout=110, cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    out = completed.stdout
    assert completed.returncode == 1, out[-3000:]
    assert "1 failed" in out and "meant to fail at step 2" in out
    assert "scenario 'meant to fail at step 2' failed (seed 77; replay with --scenario-seed 77)" in out
    assert "step 2 FAIL linear_velocity == 1 ± 0.05 within 1 s: never held" in out
    assert (tmp_path / "pictures" / "meant_to_fail.png").is_file()


@pytest.mark.timeout(120)
def test_the_heartbeat_scenario_fails_on_a_cart_without_loss_handling():
    result = run_scenario(HEARTBEAT, cart=BROKEN_CART)
    assert not result.passed
    failed = {(failure.step, failure.expectation.describe()) for failure in result.failures}
    assert (3, "can:right.commanded_velocity == 0 within 0.7 s") in failed, result.report()
    assert (3, "can:right.commanded_velocity == 0 throughout 0.2 s, from 0.7 s after the step") in failed
    assert (3, "a toast matching 'drive lost \\\\(left\\\\)' within 0.7 s") in failed, result.report()
    right = next(f for f in result.failures if f.expectation.series == "can:right.commanded_velocity")
    assert abs(right.seen) > 100  # still commanded: the cart drives the wheel that is left
