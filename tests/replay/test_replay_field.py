"""``ladder replay`` of a field recording, made here for real: ``ladder run --config RUN.toml
--record F.mcap`` (a run config like carts/configs/diff_drive.real.toml, no [bench] table) against
CANopen drives and a BMS simulated standalone (started through the bench's public API, reached
over the bus they report, as the cart controller reaches real drives). During the run a person
writes through the dashboard (HTTP with the token): drive at 0.5 m/s, later `enabled = false`,
then `enabled = true`; and the world acts: the battery drops to 15 % (the simulator's control),
so the cart goes low.

A field recording has writes but no faults (the battery happened in the world), so the replay on
the cart's bench config sends the writes and cannot make the battery low: it says so, and the
decisions the battery caused (low_battery, the "battery low" toast) diverge, while the one the
writes decided (stop_reason "disabled") agrees on the same code and diverges on a cart whose
protective stop forgets `enabled` (KeepsDrivingWhenDisabled below).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from bench import BenchPeers, read_bench_settings
from carts.common import ProtectiveStop
from carts.diff_drive import DiffDriveCart
from ladder import use_ladder_logic
from ladder.dashboard import TOKEN_HEADER
from ladder.recording import read_recording

pytestmark = pytest.mark.timeout(240)

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve()
MUTATED = f"{HERE.relative_to(REPO)}:KeepsDrivingWhenDisabled"
REAL_CONFIG = REPO / "carts" / "configs" / "diff_drive.real.toml"
BENCH_CONFIG = REPO / "carts" / "configs" / "diff_drive.bench.toml"
RUN_S = 9.0
#: How long one condition may take to show on the dashboard (a loaded 2-core machine).
CONDITION_TIMEOUT_S = 4.0
LOW_TOAST = "battery low (15 %): speed limited"


class IgnoresEnabled(ProtectiveStop):
    def update(self, causes: Any, enabled: bool, reset_faults: bool, now_ms: float) -> str:
        return super().update(causes, True, reset_faults, now_ms)


class KeepsDrivingWhenDisabled(DiffDriveCart):
    """diff_drive whose protective stop does not hold the cart for `enabled = false` (the bug a
    field replay must find: it follows from a write alone)."""

    @use_ladder_logic(interval_ms=20)
    class Control(DiffDriveCart.Control):
        def __init__(self) -> None:
            super().__init__()
            self.protective_stop = IgnoresEnabled()


def start_simulators() -> BenchPeers:
    """Two CiA 402 drives and a BMS at 80 % in a process of their own, as diff_drive's bench has
    them, reached across processes (a CAN hub's socket, or vcan0 where it is up)."""
    table = {"simulators_in": "process", "simulator": [{
        "kind": "canopen", "name": "can", "bus": {"interface": "virtual", "channel": "replay-field"},
        "drives": [1, 2], "bms": [10], "bms_state_of_charge": 80.0}]}
    cart_config = {"can": {"bus": {"interface": "${can.interface}", "channel": "${can.channel}"}}}
    settings = read_bench_settings(table, "field-simulators", cart_config)
    return BenchPeers(settings, cart_config, "field-simulators").start()


def run_config(folder: Path, bus: dict[str, str]) -> Path:
    """diff_drive.real.toml pointed at the simulators' bus: no [bench] table, a run config. The
    drives answer across processes (late TPDOs on a loaded machine: 15 SYNCs, as the bench has
    it), the battery goes low 0.3 s after reading low, and Control is not asked SCHED_FIFO here."""
    text = REAL_CONFIG.read_text()
    changes = [
        ('bus = { interface = "socketcan", channel = "can0" }',
         f'bus = {{ interface = "{bus["interface"]}", channel = "{bus["channel"]}" }}'),
        ("battery_recovered_percent = 30\n", "battery_recovered_percent = 30\nlow_battery_delay_ms = 300\n"),
        ("velocity_units_per_rpm = 1.0\n", "velocity_units_per_rpm = 1.0\ntpdo_timeout_syncs = 15\n"),
        ("realtime = true\n", "realtime = false\n"),
    ]
    for old, new in changes:
        assert old in text, old
        text = text.replace(old, new)
    assert "[bench]" not in text
    path = folder / "diff_drive.field.toml"
    path.write_text(text)
    return path


@dataclass
class Dashboard:
    url: str
    token: str

    def state(self) -> dict[str, Any]:
        with urllib.request.urlopen(f"{self.url}api/state", timeout=10) as reply:
            return json.loads(reply.read())["sample"]["fields"]

    def write(self, name: str, value: object) -> None:
        request = urllib.request.Request(f"{self.url}api/fields/{name}", data=json.dumps({"value": value}).encode(),
                                         method="POST", headers={TOKEN_HEADER: self.token,
                                                                 "Content-Type": "application/json"})
        with urllib.request.urlopen(request, timeout=10) as reply:
            assert reply.status == 200, (name, value, reply.status)

    def wait_for(self, what: str, condition: Callable[[dict[str, Any]], bool]) -> None:
        """Until the cart's fields, as the dashboard shows them, meet ``condition``."""
        deadline = time.monotonic() + CONDITION_TIMEOUT_S
        fields = self.state()
        while not condition(fields):
            assert time.monotonic() < deadline, f"{what}: not within {CONDITION_TIMEOUT_S} s; fields {fields}"
            time.sleep(0.05)  # polling another process's state: there is no event to wait on
            fields = self.state()


@dataclass
class FieldRun:
    recording: Path
    stderr: str


def read_dashboard(process: subprocess.Popen[str], lines: list[str], found: threading.Event) -> None:
    assert process.stderr is not None
    for line in process.stderr:
        lines.append(line)
        if line.startswith("dashboard: "):
            found.set()
    found.set()  # the process ended without one: the waiter sees no line


@pytest.fixture(scope="module")
def field_run(tmp_path_factory: pytest.TempPathFactory) -> FieldRun:
    folder = tmp_path_factory.mktemp("field")
    peers = start_simulators()
    try:
        config = run_config(folder, peers.values["can"])
        recording = folder / "field.mcap"
        environment = {key: value for key, value in os.environ.items() if key != "JOURNAL_STREAM"}
        process = subprocess.Popen(
            [sys.executable, "-m", "ladder", "--log-level", "warning", "run", "diff_drive", "--config", str(config),
             "--record", str(recording), "--duration", str(RUN_S), "--dashboard", "127.0.0.1:0"],
            cwd=REPO, env=environment, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        lines: list[str] = []
        found = threading.Event()
        reader = threading.Thread(target=read_dashboard, args=(process, lines, found), daemon=True)
        reader.start()
        try:
            assert found.wait(60), "ladder run showed no dashboard line within 60 s"
            announced = [m for line in lines if (m := re.match(r"dashboard: (\S+) \(token for writes: (\S+)\)", line))]
            assert announced, "".join(lines)
            dashboard = Dashboard(announced[0].group(1), announced[0].group(2))
            dashboard.wait_for("the battery read at 80 %", lambda f: f["state_of_charge"] == pytest.approx(80, abs=1))
            dashboard.write("linear_velocity_cmd", 0.5)
            dashboard.wait_for("the cart driving", lambda f: (f["linear_velocity"] or 0.0) > 0.35)
            peers.inject("can", "bms10", "state_of_charge", percent=15)  # the world: the battery runs low
            dashboard.wait_for("the cart low on battery", lambda f: f["low_battery"] is True)
            dashboard.write("enabled", False)
            dashboard.wait_for("the drives disabled", lambda f: f["stop_reason"] == "disabled"
                               and f["drive_states"] == "left=disabled right=disabled")
            dashboard.write("enabled", True)
            dashboard.wait_for("the cart driving again", lambda f: f["stop_reason"] == ""
                               and (f["linear_velocity"] or 0.0) > 0.2)
            assert process.wait(RUN_S + 30) == 0, "".join(lines)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
            reader.join(10)
        return FieldRun(recording, "".join(lines))
    finally:
        peers.stop()


def ladder_replay(*arguments: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ladder", "--log-level", "warning", "replay", *map(str, arguments)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)


def shown(run: subprocess.CompletedProcess[str]) -> str:
    return f"exit {run.returncode}\n--- stdout\n{run.stdout[-4000:]}\n--- stderr\n{run.stderr[-3000:]}"


def verdict(run: subprocess.CompletedProcess[str], series: str) -> str:
    [line] = [line.strip() for line in run.stdout.splitlines()
              if line.strip().startswith((f"PASS {series}:", f"FAIL {series}:"))]
    return line


def test_the_field_recording_holds_the_dashboards_writes_and_no_bench(field_run: FieldRun) -> None:
    data = read_recording(field_run.recording)
    assert data.run["command"] == "run" and data.run["cart"] == "DiffDriveCart"
    assert "[bench]" not in Path(data.run["config"]).read_text()
    assert not [name for name in data.timeline.series if ":" in name and not name.startswith("loop:")]
    assert [(w.field, w.value, w.source) for w in data.writes] == [
        ("linear_velocity_cmd", 0.5, "dashboard"), ("enabled", False, "dashboard"), ("enabled", True, "dashboard")]
    assert data.faults == []  # the battery ran low in the world: no fault event
    assert LOW_TOAST in [toast.text for toast in data.timeline.toasts]
    assert any(value is True for _, value in data.timeline.series["low_battery"])


def test_the_replay_says_the_world_is_not_replayed_and_the_decisions_it_caused_diverge(field_run: FieldRun) -> None:
    run = ladder_replay(field_run.recording)
    assert run.returncode == 1, shown(run)
    assert "(field recording of cart DiffDriveCart" in run.stdout, shown(run)
    assert "replayed 3 writes and 0 faults" in run.stdout, shown(run)
    assert ("note: a field recording: its 3 writes are replayed, not what the world did (a battery running low, "
            "a drive faulting, a cable cut are not in it)") in run.stdout, shown(run)
    assert "the recorded config" in run.stdout and "is not a bench config: replaying on" in run.stdout, shown(run)
    # The battery's consequences are the world's: the bench's BMS stays at 80 %.
    low = verdict(run, "low_battery")
    assert low.startswith("FAIL") and "recorded True, replay False" in low, shown(run)
    toasts = verdict(run, "toasts")
    assert toasts.startswith("FAIL") and LOW_TOAST in toasts, shown(run)
    # What the writes decided agrees.
    assert verdict(run, "stop_reason").startswith("PASS"), shown(run)
    assert run.stdout.strip().splitlines()[-1].endswith("; a field recording: what the world did is not replayed")


def test_a_decision_the_writes_made_replays_green_on_the_same_code(field_run: FieldRun) -> None:
    run = ladder_replay(field_run.recording, "--compare", "stop_reason")
    assert run.returncode == 0, shown(run)
    assert verdict(run, "stop_reason").startswith("PASS"), shown(run)
    assert run.stdout.strip().splitlines()[-1].startswith("PASS replay of field.mcap: 1 series"), shown(run)


def test_a_cart_that_forgets_enabled_replays_red_naming_stop_reason(field_run: FieldRun) -> None:
    run = ladder_replay(field_run.recording, "--compare", "stop_reason", "--cart", MUTATED, "--config", BENCH_CONFIG)
    assert run.returncode == 1, shown(run)
    line = verdict(run, "stop_reason")
    found = re.search(r"first divergence at ([\d.]+) s: recorded 'disabled', replay ''", line)
    assert found, shown(run)
    [disabled] = [write.time for write in read_recording(field_run.recording).writes if write.value is False]
    assert float(found.group(1)) == pytest.approx(disabled, abs=0.3), line
    assert "stop_reason at" in run.stdout.strip().splitlines()[-1], shown(run)
