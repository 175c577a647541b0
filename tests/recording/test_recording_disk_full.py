"""A recording on a disk that fills: the loops keep time, the run is told, the counts are true and
the files read back whole.

Seen before: the loops kept time and the log said the recording stopped, but the summary said
``0.00 MB`` (``"bytes": 0``) though 300 kB were written, no toast came, and the CAN log's last
line was torn (``can.LogReader`` stopped with a ValueError). The disk here is a small tmpfs
mounted for the test (root only).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import can
import pytest

from ladder.recording import read_recording

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def small_disk(tmp_path: Path):
    if os.geteuid() != 0:
        pytest.skip("needs root to mount a small tmpfs")
    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k,mode=0700", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {made.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


@pytest.mark.timeout(90)
def test_a_full_disk_stops_the_recording_with_a_toast_true_byte_counts_and_whole_lines(small_disk: Path,
                                                                                          tmp_path: Path):
    summary_path = tmp_path / "summary.json"
    result = subprocess.run(
        [sys.executable, "-m", "ladder", "bench", "diff_drive", "--duration", "6", "--no-dashboard",
         "--record", str(small_disk / "run.mcap"), "--summary-json", str(summary_path)],
        cwd=REPO, capture_output=True, text=True, timeout=80,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads(summary_path.read_text())
    recording = summary["recording"]
    on_disk = sum(path.stat().st_size for path in small_disk.iterdir() if path.is_file())
    print(f"recording report: {recording['bytes']} bytes; on the disk: {on_disk} bytes; toasts: {summary['toasts']}")
    assert recording["bytes"] == on_disk > 0, (recording, on_disk)
    assert any("stopped" in toast and ("recording" in toast or "CAN log" in toast) for toast in summary["toasts"]), \
        summary["toasts"]
    control = summary["loops"]["Control"]
    assert control["ticks"] >= 0.9 * 50 * summary["ran_s"], "the loops kept their time"
    logs = [path for path in small_disk.iterdir() if path.suffix == ".log"]
    assert logs, list(small_disk.iterdir())
    for log in logs:
        assert log.read_bytes().endswith(b"\n") or log.stat().st_size == 0, f"{log} ends in a torn line"
        frames = list(can.LogReader(str(log)))  # every line reads back
        assert frames, log
    # The MCAP file reads back as far as it got (the CAN log may have taken the disk before its
    # first chunk): what it holds, or one line saying it holds nothing, never a traceback.
    plot = subprocess.run([sys.executable, "-m", "ladder", "plot", str(small_disk / "run.mcap"),
                           "-o", str(tmp_path / "run.png")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert "Traceback" not in plot.stderr, plot.stderr[-2000:]
    if plot.returncode == 0:
        assert read_recording(small_disk / "run.mcap").problems, "a cut-short file says so"
    else:
        assert plot.returncode == 2 and len(plot.stderr.strip().splitlines()) == 1, plot.stderr
        assert "run.mcap" in plot.stderr and "holds no messages" in plot.stderr
