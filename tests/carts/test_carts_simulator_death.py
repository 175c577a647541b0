"""A bench whose simulators' process dies: a lost bus, said by name, and a failed run.

Seen before the CAN hub was ours: after ``kill -KILL`` of the simulators' child process both
reference carts exited 0 and nothing said so; diff_drive's Control loop crashed on the hub's
closed WebSocket and restarted for seconds, no ``drive lost`` toast came, and shutdown() logged a
BrokenPipeError traceback. A transport that goes away is a lost bus: every drive on it is lost
(the cart stops and toasts as for any loss), no loop restarts, and the bench ends with exit 1.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.support import time_factor

REPO = Path(__file__).resolve().parents[2]


def children_of(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            found += [int(child) for child in (task / "children").read_text().split()]
        except OSError:
            continue
    return found


def command_line(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def wait_for(condition, timeout_s: float, step_s: float = 0.05):
    deadline = time.monotonic() + timeout_s * time_factor()
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(step_s)  # polling another process's state: nothing to wait on
    return None


@pytest.mark.timeout(90)
@pytest.mark.parametrize("cart, lost", [
    ("diff_drive", "drive lost"),
    ("modbus_vfd", "vfd offline"),
])
def test_a_killed_simulator_process_is_a_lost_bus_a_toast_and_exit_1(tmp_path: Path, cart: str, lost: str):
    summary_path = tmp_path / "summary.json"
    ladder = subprocess.Popen(
        [sys.executable, "-m", "ladder", "bench", cart, "--duration", "6", "--no-dashboard",
         "--summary-json", str(summary_path)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        child = wait_for(lambda: next((pid for pid in children_of(ladder.pid)
                                       if "bench peers" in command_line(pid)), None), 20.0)
        assert child is not None, "no simulators' child process appeared"
        time.sleep(2.0)  # the cart drives on its simulated drives for a while first
        killed_at = time.monotonic()
        os.kill(child, signal.SIGKILL)
        stdout, stderr = ladder.communicate(timeout=60)
    finally:
        if ladder.poll() is None:
            ladder.kill()
            ladder.wait()
    ended_after_s = time.monotonic() - killed_at
    summary = json.loads(summary_path.read_text())
    toasts = summary["toasts"]  # each as the log and the live view describe it
    print(f"ladder exited {ladder.returncode} {ended_after_s:.1f} s after the kill; toasts: {toasts}")
    assert ladder.returncode == 1, (stdout[-2000:], stderr[-3000:])
    assert summary["simulators_failure"].endswith("died (signal 9)"), summary["simulators_failure"]
    assert any("simulator " in text and "died (signal 9)" in text for text in toasts), toasts
    assert any(lost in text for text in toasts), toasts
    for name, loop in summary["loops"].items():
        assert loop["restarts"] == 0 and loop["errors"] == 0, (name, loop["last_error"])
    assert "Traceback" not in stderr, stderr[-3000:]
    assert "Ladder broken" not in " ".join(toasts)
