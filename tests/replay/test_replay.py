"""``ladder replay``: a recorded bench run of diff_drive (a write, then the BMS dropping to 15 %,
so the cart limits its speed) replayed by the command. On the same code the runs agree (exit 0);
on a cart that forgets the low-battery speed limit (``UnlimitedOnLowBattery`` below, run with
``--cart tests/replay/test_replay.py:UnlimitedOnLowBattery``) they diverge (exit 1), and the verdict
names linear_velocity, when it first diverged and by how much. The saved scenario loads and
passes; bad input is exit 2 with a line naming what was wrong.
"""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from pathlib import Path

import pytest

from carts.common import clamp
from carts.diff_drive import DiffDriveCart
from ladder.recording import read_recording
from ladder.scenario import load_scenario, run_scenario

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve()
MUTATED = f"{HERE.relative_to(REPO)}:UnlimitedOnLowBattery"
FAULT_AT_S = 1.0
DURATION_S = 3.5
#: The limit on a low battery: 1.2 m/s x 0.25; commanded 0.5.
LIMITED_MPS, COMMANDED_MPS = 0.3, 0.5

SCENARIO = textwrap.dedent(f"""
    [scenario]
    name = "replay fixture: low battery while driving"
    cart = "diff_drive"
    config = "{REPO / 'carts' / 'configs' / 'diff_drive.bench.toml'}"
    duration_s = {DURATION_S}

    [config]
    cart = {{ low_battery_delay_ms = 300 }}

    [[step]]
    at_s = 0.3
    set = {{ linear_velocity_cmd = {COMMANDED_MPS} }}

    [[step]]
    at_s = {FAULT_AT_S}
    fault = {{ simulator = "can", device = "bms", kind = "state_of_charge", percent = 15 }}
    expect = {{ field = "linear_velocity", equals = {LIMITED_MPS}, tolerance = 0.03, within_s = 2.0 }}
""")


class UnlimitedOnLowBattery(DiffDriveCart):
    """diff_drive with the low-battery speed factor not applied (the bug a replay must find)."""

    def wheel_targets_mps(self) -> tuple[float, float]:
        geometry = self.geometry
        linear = clamp(self.linear_velocity_cmd, geometry.max_linear_mps)
        angular = clamp(self.angular_velocity_cmd, geometry.max_angular_radps)
        half_track = geometry.track_width_m / 2.0
        return linear - angular * half_track, linear + angular * half_track


@dataclass
class Replayed:
    returncode: int
    stdout: str
    stderr: str

    def __repr__(self) -> str:
        return f"exit {self.returncode}\n--- stdout\n{self.stdout[-4000:]}\n--- stderr\n{self.stderr[-3000:]}"


def ladder_replay(*arguments: str | Path, timeout: float = 120.0) -> Replayed:
    completed = subprocess.run([sys.executable, "-m", "ladder", "--log-level", "warning", "replay", *map(str, arguments)],
                               cwd=REPO, capture_output=True, text=True, timeout=timeout)
    return Replayed(completed.returncode, completed.stdout, completed.stderr)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The recording of the scenario's run (a write, a fault), which passed."""
    folder = tmp_path_factory.mktemp("replay")
    scenario = folder / "low_battery.scenario.toml"
    scenario.write_text(SCENARIO)
    result = run_scenario(scenario, record=folder / "low_battery.mcap")
    assert result.passed, result.report()
    return folder / "low_battery.mcap"


@pytest.fixture(scope="module")
def green(recorded: Path) -> tuple[Replayed, Path]:
    """The same code replaying it, with every output asked for."""
    folder = recorded.parent
    run = ladder_replay(recorded, "--record", folder / "again.mcap", "--junit", folder / "junit.xml",
                        "--plot", folder / "both.png", "--save-scenario", folder / "saved.scenario.toml")
    return run, folder


@pytest.mark.timeout(180)
def test_the_same_code_replays_green(green: tuple[Replayed, Path]) -> None:
    run, folder = green
    assert run.returncode == 0, run
    lines = run.stdout.splitlines()
    for series in ("linear_velocity", "state_of_charge", "can:left.commanded_velocity", "can:right.controlword"):
        assert any(line.strip().startswith(f"PASS {series}:") for line in lines), run
    assert any(line.strip().startswith("PASS toasts: ") for line in lines), run
    assert any(line.startswith("PASS replay of low_battery.mcap") for line in lines), run
    suite = ElementTree.parse(folder / "junit.xml").getroot().find("testsuite")
    assert suite is not None and suite.get("failures") == "0" and int(suite.get("tests", "0")) >= 10
    assert (folder / "both.png").stat().st_size > 30_000


@pytest.mark.timeout(180)
def test_the_new_run_is_recorded_with_the_writes_and_faults_it_replayed(recorded: Path, green) -> None:
    run, folder = green
    old, new = read_recording(recorded), read_recording(folder / "again.mcap")
    assert [(w.field, w.value, w.source) for w in old.writes] == [("linear_velocity_cmd", COMMANDED_MPS, "scenario")]
    assert [(w.field, w.value, w.source) for w in new.writes] == [("linear_velocity_cmd", COMMANDED_MPS, "replay")]
    assert [(f.device, f.fault, f.arguments) for f in new.faults] == [(f.device, f.fault, f.arguments)
                                                                       for f in old.faults]
    assert [(f.device, f.fault, f.arguments) for f in old.faults] == [("can:bms", "state_of_charge", {"percent": 15.0})]
    # At the recorded times (seconds since the loops started), to within a loaded machine's wake-up.
    for before, after in zip([*old.writes, *old.faults], [*new.writes, *new.faults]):
        assert after.time == pytest.approx(before.time, abs=0.05), (before, after)
    assert new.run["command"] == "replay" and new.run["replay_of"] == str(recorded)


@pytest.mark.timeout(180)
def test_a_cart_without_the_low_battery_limit_replays_red_naming_the_field_time_and_size(recorded: Path) -> None:
    run = ladder_replay(recorded, "--cart", MUTATED)
    assert run.returncode == 1, run
    [line] = [line.strip() for line in run.stdout.splitlines() if line.strip().startswith("FAIL linear_velocity:")]
    found = re.search(r"first divergence at ([\d.]+) s: recorded ([\d.-]+), replay ([\d.-]+) \(differ by ([\d.]+)\)"
                      r".*largest at ([\d.]+) s: recorded ([\d.-]+), replay ([\d.-]+) \(differ by ([\d.]+)\)", line)
    assert found, line
    first_s, first_old, first_new, first_size = map(float, found.group(1, 2, 3, 4))
    largest_s, largest_old, largest_new, largest_size = map(float, found.group(5, 6, 7, 8))
    # The cart went low after the fault (+ the BMS's report, + the 300 ms delay), then ramped down.
    assert FAULT_AT_S < first_s < DURATION_S
    assert first_size == pytest.approx(abs(first_old - first_new), abs=1e-3) and first_size > 0.02
    # At its largest, the recording is at the limit and the replay still at the command.
    assert largest_old == pytest.approx(LIMITED_MPS, abs=0.03)
    assert largest_new == pytest.approx(COMMANDED_MPS, abs=0.03)
    assert largest_size == pytest.approx(COMMANDED_MPS - LIMITED_MPS, abs=0.04)
    assert first_s <= largest_s < DURATION_S
    last = run.stdout.strip().splitlines()[-1]
    assert last.startswith("FAIL replay of low_battery.mcap") and "linear_velocity at" in last, run
    assert "note: a recording of cart DiffDriveCart, replayed on UnlimitedOnLowBattery" in run.stdout


@pytest.mark.timeout(180)
def test_the_saved_scenario_loads_and_passes_on_the_same_code(green) -> None:
    run, folder = green
    path = folder / "saved.scenario.toml"
    assert f"scenario: {path}" in run.stdout, run
    scenario = load_scenario(path)
    assert [step.set for step in scenario.steps if step.set] == [{"linear_velocity_cmd": COMMANDED_MPS}]
    [fault] = [step.fault for step in scenario.steps if step.fault is not None]
    assert (fault.device, fault.kind, fault.arguments) == ("can:bms", "state_of_charge", {"percent": 15.0})
    toasts = [expectation for expectation in scenario.expectations if expectation.subject == "toast"]
    assert [re.sub(r"\\(.)", r"\1", expectation.series) for expectation in toasts] == [
        "battery low (15 %): speed limited"]
    assert scenario.config_patch == {"cart": {"low_battery_delay_ms": 300}}
    result = run_scenario(scenario)
    assert result.passed, result.report()


@pytest.mark.timeout(60)
def test_bad_input_is_exit_2_naming_what_was_wrong(recorded: Path, tmp_path: Path) -> None:
    missing = ladder_replay(tmp_path / "nothing.mcap")
    assert missing.returncode == 2 and f"{tmp_path / 'nothing.mcap'}': no such recording" in missing.stderr, missing
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all\n" * 10)
    damaged = ladder_replay(garbage)
    assert damaged.returncode == 2 and "garbage.mcap': the recording holds no messages" in damaged.stderr, damaged
    other_cart = ladder_replay(recorded, "--cart", "modbus_vfd")
    assert other_cart.returncode == 2, other_cart
    assert "linear_velocity_cmd: not an upper_io field of ModbusVfdCart" in other_cart.stderr, other_cart
    tolerance = ladder_replay(recorded, "--tolerance", "linear_velocity=fast")
    assert tolerance.returncode == 2, tolerance
    assert "--tolerance 'linear_velocity=fast': absolute: expected a number, got 'fast'" in tolerance.stderr
    typo = ladder_replay(recorded, "--tolerance", "linear_velocty=0.1")
    assert typo.returncode == 2 and "--tolerance 'linear_velocty': no compared series matches it" in typo.stderr
    compare = ladder_replay(recorded, "--compare", "stop_reasn")
    assert compare.returncode == 2 and "--compare 'stop_reasn': no such series in the recording" in compare.stderr
    for run in (missing, damaged, other_cart, tolerance, typo, compare):
        assert "Traceback" not in run.stderr and run.stdout == "", run
