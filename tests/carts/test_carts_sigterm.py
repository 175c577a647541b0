"""SIGTERM to ``ladder run`` on a cart whose simulated drive runs in another process.

The simulated VFD and BMS run in a process of their own (``python -m carts.bench peers --trace``),
which prints an ``event`` line, stamped with the system-wide monotonic clock, each time the
drive's enable state or setpoint changes, at the write that changed it. The test sends SIGTERM
once the cart drives, and checks from those lines that the drive was commanded to zero and
disabled before the ``ladder run`` process exited.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivers.testing import start_ready_process

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "carts" / "configs"

EVENT = re.compile(r"^event (?P<time>[0-9.]+) (?P<name>\S+) enabled=(?P<enabled>[01]) command=(?P<command>\S+)$")


def drive_events(lines: list[str]) -> list[tuple[float, bool, float]]:
    events = []
    for line in lines:
        match = EVENT.match(line.strip())
        if match and match["name"] == "vfd:drive":
            events.append((float(match["time"]), match["enabled"] == "1", float(match["command"])))
    return events


@pytest.mark.timeout(60)
def test_sigterm_commands_the_drive_to_zero_and_disables_it_before_exit(tmp_path: Path):
    bench_config = CONFIGS / "modbus_vfd.bench.toml"
    peers = start_ready_process(
        [sys.executable, "-m", "carts.bench", "peers", "--config", str(bench_config), "--trace"],
        cwd=REPO, name="simulated VFD",
    )
    try:
        port = int(re.search(r'"port": (\d+)', peers.wait_for_line("ready", 20)).group(1))
        config = tmp_path / "cart.toml"
        config.write_text(bench_config.read_text().replace('"${vfd.port}"', str(port)))
        cart = subprocess.Popen(
            [sys.executable, "-m", "ladder", "run", f"{REPO}/tests/carts/moving_vfd_cart.py:MovingVfdCart",
             "--config", str(config)],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        try:
            peers.wait_for_line(lambda line: bool((m := EVENT.match(line.strip())))
                                and m["enabled"] == "1" and float(m["command"]) > 100, 20)
            signalled = time.monotonic()
            cart.send_signal(signal.SIGTERM)
            stdout, stderr = cart.communicate(timeout=15)
            exited = time.monotonic()
        finally:
            cart.kill()
        assert cart.returncode == 0, stderr
        assert exited - signalled < 5.0, "the stop took too long"
        assert "SIGTERM received" in stderr

        events = drive_events(peers.lines)
        moving = [event for event in events if event[1] and event[2] > 100]
        assert moving, events
        after_signal = [event for event in events if event[0] >= signalled]
        stopped = [event for event in after_signal if not event[1] and event[2] == 0.0]
        assert stopped, f"the drive was never commanded to zero and disabled: {events}"
        assert stopped[0][0] < exited, (stopped[0], exited)
        # Nothing enabled it again afterwards.
        assert not any(event[1] for event in events if event[0] > stopped[0][0])
    finally:
        peers.stop()
