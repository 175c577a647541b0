"""Recorded runs of the ``ladder`` command, and the ``mcap`` package's reader of what they wrote."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "carts" / "configs"


@dataclass
class LadderRun:
    """A finished ``ladder`` command: exit code, output, summary, and the wall clock around it."""

    returncode: int
    stdout: str
    stderr: str
    summary: dict[str, Any] | None
    began_ns: int
    ended_ns: int

    def __repr__(self) -> str:
        return f"exit {self.returncode}\n--- stdout\n{self.stdout[-3000:]}\n--- stderr\n{self.stderr[-3000:]}"


def run_ladder(*arguments: str | Path, summary: Path | None = None, timeout: float = 90.0) -> LadderRun:
    """Run ``python -m ladder ARGUMENTS`` to its end, with ``--summary-json SUMMARY`` when given."""
    extra = ["--summary-json", str(summary)] if summary is not None else []
    began = time.time_ns()
    completed = subprocess.run(
        [sys.executable, "-m", "ladder", "--log-level", "warning", *map(str, arguments), *extra],
        cwd=REPO, capture_output=True, text=True, timeout=timeout,
    )
    ended = time.time_ns()
    loaded = json.loads(summary.read_text()) if summary is not None and summary.exists() else None
    return LadderRun(completed.returncode, completed.stdout, completed.stderr, loaded, began, ended)


def in_process(text: str) -> str:
    """A bench config's text with its simulators in the cart's process: the CAN bus is then the
    config's `virtual` channel itself (its name is the log's), not a hub in another process."""
    assert text.count('simulators_in = "auto"') == 1
    return text.replace('simulators_in = "auto"', 'simulators_in = "cart"')


def in_process_bench_config(folder: Path) -> Path:
    """The differential-drive bench config, its simulated nodes in the cart's process."""
    path = folder / "diff_drive.in_process.bench.toml"
    path.write_text(in_process((CONFIGS / "diff_drive.bench.toml").read_text()))
    return path


def low_battery_bench_config(folder: Path) -> Path:
    """The differential-drive bench config with a BMS at 15 %: the cart toasts "battery low"
    0.3 s after the first reading, so a short run has a toast to record (simulators in the cart's
    process, on the virtual bus)."""
    text = in_process((CONFIGS / "diff_drive.bench.toml").read_text())
    changed = text.replace("bms_state_of_charge = 80.0", "bms_state_of_charge = 15.0").replace(
        "battery_recovered_percent = 30\n", "battery_recovered_percent = 30\nlow_battery_delay_ms = 300\n")
    assert changed.count("15.0") == 1 and "low_battery_delay_ms = 300" in changed
    path = folder / "diff_drive.low_battery.bench.toml"
    path.write_text(changed)
    return path


def mcap_messages(path: Path) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """Every message of one MCAP file by topic, as (log time, decoded JSON), read with the
    ``mcap`` package's own reader."""
    from mcap.reader import make_reader

    by_topic: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    with open(path, "rb") as file:
        for _schema, channel, message in make_reader(file).iter_messages(log_time_order=True):
            by_topic.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    return by_topic
