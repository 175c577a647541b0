"""SIGTERM to ``ladder run`` on a cart whose simulated drives run in another process.

The simulated drives and BMS run in a process of their own (``python -m bench peers
--trace``), which prints an ``event`` line, stamped with the system-wide monotonic clock, each
time a drive's enable state or command changes (the Modbus VFD at the write that changed it, the
CiA 402 drives within 2 ms). The test sends SIGTERM once the cart drives, and checks from those
lines that every drive was commanded to zero and disabled before the ``ladder run`` process
exited. The Modbus VFD cart talks over loopback TCP; the differential-drive cart's two CiA 402
drives over a ``udp_multicast`` CAN bus in a private network namespace.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from ladder import CartHost
from ladder.configfile import read_toml
from ladder.plugins import load_cart_class
from tests.support import NetworkNamespace, multicast_bus_settings, start_ready_process

pytestmark = pytest.mark.timing  # how soon after SIGTERM the drives are zeroed and the process ends

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "carts" / "configs"

EVENT = re.compile(r"^event (?P<time>[0-9.]+) (?P<name>\S+) enabled=(?P<enabled>[01]) command=(?P<command>\S+)$")
MOVING_COMMAND = 100  # |command| above this, enabled: the drive is being driven


def drive_events(lines: list[str], drive: str) -> list[tuple[float, bool, float]]:
    """(time, enabled, command) of each change of ``drive`` the peers process traced."""
    events = []
    for line in lines:
        match = EVENT.match(line.strip())
        if match and match["name"] == drive:
            events.append((float(match["time"]), match["enabled"] == "1", float(match["command"])))
    return events


def check_stopped_before_exit(events: list[tuple[float, bool, float]], signalled: float, exited: float) -> None:
    """The drive moved, was commanded to zero and disabled after the signal and before the exit,
    and nothing enabled it again."""
    moving = [event for event in events if event[1] and abs(event[2]) > MOVING_COMMAND]
    assert moving, events
    after_signal = [event for event in events if event[0] >= signalled]
    stopped = [event for event in after_signal if not event[1] and event[2] == 0.0]
    assert stopped, f"the drive was never commanded to zero and disabled: {events}"
    assert stopped[0][0] < exited, (stopped[0], exited)
    assert not any(event[1] for event in events if event[0] > stopped[0][0])


def all_moving(drives: tuple[str, ...]) -> Callable[[str], bool]:
    """A line predicate for ``wait_for_line``: true once every one of ``drives`` was traced moving."""
    seen_moving: set[str] = set()

    def predicate(line: str) -> bool:
        match = EVENT.match(line.strip())
        if match and match["enabled"] == "1" and abs(float(match["command"])) > MOVING_COMMAND:
            seen_moving.add(match["name"])
        return seen_moving.issuperset(drives)

    return predicate


def sigterm_when_moving(cart: subprocess.Popen[str], moving: Callable[[], object]) -> tuple[float, float, str]:
    """Wait for ``moving()``, SIGTERM the cart; (signalled, exited, stderr) on the monotonic clock."""
    try:
        moving()
        signalled = time.monotonic()
        cart.send_signal(signal.SIGTERM)
        _stdout, stderr = cart.communicate(timeout=15)
        exited = time.monotonic()
    finally:
        cart.kill()
    assert cart.returncode == 0, stderr
    assert exited - signalled < 5.0, "the stop took too long"
    assert "SIGTERM received" in stderr
    return signalled, exited, stderr


@pytest.mark.timeout(60)
def test_sigterm_commands_the_drive_to_zero_and_disables_it_before_exit(tmp_path: Path):
    bench_config = CONFIGS / "modbus_vfd.bench.toml"
    peers = start_ready_process(
        [sys.executable, "-m", "bench", "peers", "--config", str(bench_config), "--trace"],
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
        signalled, exited, _stderr = sigterm_when_moving(
            cart, lambda: peers.wait_for_line(all_moving(("vfd:drive",)), 20))
        check_stopped_before_exit(drive_events(peers.lines, "vfd:drive"), signalled, exited)
    finally:
        peers.stop()


@pytest.mark.multicast
@pytest.mark.timeout(90)
def test_sigterm_zeroes_and_disables_both_canopen_drives_before_exit(
    tmp_path: Path, network_namespace: NetworkNamespace
):
    bus = multicast_bus_settings()
    bus_table = (f'{{ interface = "udp_multicast", channel = "{bus.channel}", '
                 f'options = {{ port = {bus.options["port"]} }} }}')
    bench_config = (CONFIGS / "diff_drive.bench.toml").read_text()
    simulator_bus = 'bus = { interface = "virtual", channel = "diff-drive-bench" }'
    cart_bus = 'bus = { interface = "${can.interface}", channel = "${can.channel}" }'
    assert bench_config.count(simulator_bus) == 1 and bench_config.count(cart_bus) == 1
    config = tmp_path / "cart.toml"
    config.write_text(bench_config.replace(simulator_bus, f"bus = {bus_table}").replace(cart_bus, f"bus = {bus_table}"))
    peers = network_namespace.start_ready_process(
        [sys.executable, "-m", "bench", "peers", "--config", str(config), "--trace"],
        cwd=REPO, name="simulated CiA 402 drives", timeout=20,
    )
    try:
        cart = subprocess.Popen(
            network_namespace.command(
                [sys.executable, "-m", "ladder", "run",
                 f"{REPO}/tests/carts/moving_diff_drive_cart.py:MovingDiffDriveCart", "--config", str(config)]),
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        drives = ("can:drive1", "can:drive2")
        signalled, exited, _stderr = sigterm_when_moving(
            cart, lambda: peers.wait_for_line(all_moving(drives), 30))
        for drive in drives:
            check_stopped_before_exit(drive_events(peers.lines, drive), signalled, exited)
    finally:
        peers.stop()


def start_vfd_peers(tmp_path: Path):
    """The simulated VFD and BMS in a process of their own; (peers, cart config path)."""
    bench_config = CONFIGS / "modbus_vfd.bench.toml"
    peers = start_ready_process(
        [sys.executable, "-m", "bench", "peers", "--config", str(bench_config), "--trace"],
        cwd=REPO, name="simulated VFD",
    )
    port = int(re.search(r'"port": (\d+)', peers.wait_for_line("ready", 20)).group(1))
    config = tmp_path / "cart.toml"
    config.write_text(bench_config.read_text().replace('"${vfd.port}"', str(port)))
    return peers, config


@pytest.mark.timeout(60)
def test_sigterm_with_the_control_loop_stuck_zeroes_the_drive_within_one_second(tmp_path: Path):
    """The loop that commands the drive hangs with the drive moving; SIGTERM still stops it."""
    peers, config = start_vfd_peers(tmp_path)
    try:
        cart = subprocess.Popen(
            [sys.executable, "-m", "ladder", "run", f"{REPO}/tests/carts/stuck_vfd_cart.py:StuckVfdCart",
             "--config", str(config)],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        try:
            assert cart.stdout.readline().strip() == "LOOP STUCK"
            signalled = time.monotonic()
            cart.send_signal(signal.SIGTERM)
            _stdout, stderr = cart.communicate(timeout=20)
            exited = time.monotonic()
        finally:
            cart.kill()
        events = drive_events(peers.lines, "vfd:drive")
        check_stopped_before_exit(events, signalled, exited)
        zeroed = next(event[0] for event in events if event[0] >= signalled and not event[1])
        print(f"stuck loop: SIGTERM -> drive zero and disabled {zeroed - signalled:.3f} s, "
              f"-> exit {exited - signalled:.3f} s")
        assert zeroed - signalled < 1.0, (events, stderr)
        assert exited - signalled < 3.0, stderr
        assert cart.returncode == 1, stderr  # a loop that never returned is not a clean stop
        assert "loop Control is still in operation()" in stderr
    finally:
        peers.stop()


@pytest.mark.timeout(60)
def test_a_stuck_loop_that_wakes_after_the_stop_commands_nothing(tmp_path: Path):
    """stop() gives up on the stuck tick, shutdown() zeroes and closes the drive; when the tick
    goes on and commands the drive again, the closed driver sends nothing."""
    peers, config_path = start_vfd_peers(tmp_path)
    try:
        cart_class = load_cart_class(f"{REPO}/tests/carts/stuck_vfd_cart.py:StuckVfdCart")
        config = {key: value for key, value in read_toml(config_path).items() if key != "bench"}
        stuck, release, woke = threading.Event(), threading.Event(), threading.Event()
        cart_class.events = {"stuck": stuck, "release": release, "woke": woke}
        host = CartHost(cart_class, config)
        host.start()
        try:
            assert stuck.wait(20), "the loop never got stuck"
            stop_called = time.monotonic()
            host.stop()
            stopped = time.monotonic()
        finally:
            release.set()
        assert woke.wait(10)  # the stuck tick went on and wrote to the (closed) drive
        time.sleep(0.3)  # lets a frame, had one been sent, reach the simulator and its trace
        events = drive_events(peers.lines, "vfd:drive")
        zeroed = [event for event in events if event[0] >= stop_called and not event[1]]
        assert zeroed and zeroed[0][0] - stop_called < 1.0, events
        assert stopped - stop_called < 2.0
        assert not any(event[1] for event in events if event[0] > zeroed[0][0]), events
        assert any("Control" in fault for fault in host.stop_faults), host.stop_faults
    finally:
        peers.stop()
