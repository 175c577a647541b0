"""The CAN log of a bench whose nodes run in their own process is named after the bench's channel.

Seen before: through the python-can-remote hub the log was ``run.ws_127.0.0.1_43353.log``, a new
port each run, so old logs piled up outside rotation. Through the CAN hub it is named after the
channel the hub carries (``run.diff-drive-bench.log``, as the README says), and a new recording of
the same name replaces the old one's.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(120)
def test_the_hubs_log_is_named_after_the_channel_and_replaced_by_the_next_run(tmp_path: Path):
    seen = []
    for _ in range(2):
        result = subprocess.run(
            [sys.executable, "-m", "ladder", "bench", "diff_drive", "--duration", "2", "--no-dashboard",
             "--record", str(tmp_path / "run.mcap")],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )
        assert result.returncode == 0, result.stderr[-3000:]
        seen.append(sorted(path.name for path in tmp_path.iterdir()))
    if "runs on SocketCAN" in result.stderr:
        pytest.skip("vcan0 is up: the bench used it, not the hub")
    assert seen[0] == seen[1] == ["run.diff-drive-bench.log", "run.mcap"], seen
