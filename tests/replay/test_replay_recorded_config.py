"""A recording keeps the config its run started with (``effective_config`` in its ``ladder.run``
metadata: the bench config with the scenario's ``[config]`` laid over it), so a scenario's
recording replays green after its scenario file is gone: the patch that made the cart go low
within 0.3 s (not the bench config's 2 s) is in the recording, not only in the file.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from ladder.configfile import read_toml
from ladder.recording import read_recording
from ladder.scenario import load_scenario, run_scenario

pytestmark = pytest.mark.timeout(180)

REPO = Path(__file__).resolve().parents[2]
BENCH_CONFIG = REPO / "carts" / "configs" / "diff_drive.bench.toml"

# The cart goes low 0.3 s after the BMS reports 15 % (the bench config says 2 s): with the
# bench config alone the replay's speed would stay at 0.5 m/s for 1.7 s longer than recorded.
SCENARIO = textwrap.dedent(f"""
    [scenario]
    name = "recorded config: low battery while driving"
    cart = "diff_drive"
    config = "{BENCH_CONFIG}"
    duration_s = 3.5

    [config]
    cart = {{ low_battery_delay_ms = 300 }}

    [[step]]
    at_s = 0.3
    set = {{ linear_velocity_cmd = 0.5 }}

    [[step]]
    at_s = 1.0
    fault = {{ simulator = "can", device = "bms", kind = "state_of_charge", percent = 15 }}
    expect = {{ field = "linear_velocity", equals = 0.3, tolerance = 0.03, within_s = 1.5 }}
""")


def ladder_replay(*arguments: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ladder", "--log-level", "warning", "replay", *map(str, arguments)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)


def test_a_scenarios_recording_replays_green_with_its_scenario_file_gone(tmp_path: Path) -> None:
    scenario_file = tmp_path / "scenarios" / "low_battery.scenario.toml"
    scenario_file.parent.mkdir()
    scenario_file.write_text(SCENARIO)
    recording = tmp_path / "low_battery.mcap"
    result = run_scenario(scenario_file, record=recording)
    assert result.passed, result.report()

    # The recorded config is the bench config's text with the [config] table laid over it.
    expected = read_toml(str(BENCH_CONFIG))
    expected["cart"]["low_battery_delay_ms"] = 300
    metadata = read_recording(recording).run
    assert json.loads(metadata["effective_config"]) == expected
    assert json.loads(metadata["config_patch"]) == {"cart": {"low_battery_delay_ms": 300}}

    scenario_file.rename(tmp_path / "moved-away.toml")
    scenario_file.parent.rmdir()
    saved = tmp_path / "saved.scenario.toml"
    run = ladder_replay(recording, "--save-scenario", saved)
    report = f"exit {run.returncode}\n{run.stdout}\n{run.stderr}"
    assert run.returncode == 0, report
    assert f"note: the scenario file {scenario_file} is not there: replaying on the config recorded with it" \
        in run.stdout, report
    assert (f"on the config recorded with it ({BENCH_CONFIG} with the [config] of scenario "
            "'recorded config: low battery while driving')") in run.stdout, report
    assert any(line.strip().startswith("PASS linear_velocity:") for line in run.stdout.splitlines()), report
    assert any(line.startswith("PASS replay of low_battery.mcap") for line in run.stdout.splitlines()), report
    # The scenario it saves carries the [config] table the file had.
    assert load_scenario(saved).config_patch == {"cart": {"low_battery_delay_ms": 300}}


def test_a_config_given_with_config_replaces_the_recorded_one_and_its_patch(tmp_path: Path) -> None:
    scenario_file = tmp_path / "low_battery.scenario.toml"
    scenario_file.write_text(SCENARIO)
    recording = tmp_path / "low_battery.mcap"
    assert run_scenario(scenario_file, record=recording).passed
    scenario_file.unlink()
    # On the bench config alone the cart goes low 2 s after the fault, not 0.3 s: the speed the
    # recording has at 0.3 m/s from about 1.5 s is still 0.5 m/s in the replay then.
    run = ladder_replay(recording, "--config", BENCH_CONFIG)
    report = f"exit {run.returncode}\n{run.stdout}\n{run.stderr}"
    assert run.returncode == 1, report
    assert run.stdout.splitlines()[0].endswith(f"on {BENCH_CONFIG}"), report
    assert any(line.strip().startswith("FAIL linear_velocity:") for line in run.stdout.splitlines()), report
