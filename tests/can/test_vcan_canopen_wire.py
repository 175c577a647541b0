"""CANopen on a real SocketCAN vcan0, judged by can-utils: ``candump -L`` records, ``cansend`` drives.

Both tools are independent of this project's code (and of python-can). ``candump -L`` records a
bench run of the reference differential-drive cart (two simulated CiA 402 drives and a BMS, each
side on its own SocketCAN socket); every frame is then checked against the CiA 301 predefined connection set
written out below. ``cansend`` then drives a simulated drive's NMT state from outside, seen in its
heartbeat through candump. Those two are marked ``vcan``: ``tools/vcan-vm`` runs them in a VM
whose kernel has CAN, where Python runs ~18x slower (``LADDER_TEST_TIME_FACTOR``): periods and waits are scaled.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.support import PYTHON, start_ready_process, time_factor

REPO = Path(__file__).resolve().parents[2]
FACTOR = time_factor()
ANSWER_S = 2.0 * FACTOR
SILENCE_S = 0.5 * FACTOR
MARKER = "1FFFFFFF#"  # a 29-bit frame: outside CANopen's 11-bit set, it only shows candump is up

# CiA 301, predefined connection set (11-bit COB-IDs): function code -> (first, last COB-ID,
# allowed data lengths). PDOs carry 1..8 bytes: a PDO mapping nothing is disabled, never sent.
FUNCTIONS: list[tuple[str, int, int, frozenset[int]]] = [
    ("NMT", 0x000, 0x000, frozenset({2})),
    ("SYNC", 0x080, 0x080, frozenset({0})),  # no counter (0x1019 = 0)
    ("EMCY", 0x081, 0x0FF, frozenset({8})),
    ("TIME", 0x100, 0x100, frozenset({6})),
    ("TPDO1", 0x181, 0x1FF, frozenset(range(1, 9))),
    ("RPDO1", 0x201, 0x27F, frozenset(range(1, 9))),
    ("TPDO2", 0x281, 0x2FF, frozenset(range(1, 9))),
    ("RPDO2", 0x301, 0x37F, frozenset(range(1, 9))),
    ("TPDO3", 0x381, 0x3FF, frozenset(range(1, 9))),
    ("RPDO3", 0x401, 0x47F, frozenset(range(1, 9))),
    ("TPDO4", 0x481, 0x4FF, frozenset(range(1, 9))),
    ("RPDO4", 0x501, 0x57F, frozenset(range(1, 9))),
    ("SDO response", 0x581, 0x5FF, frozenset({8})),
    ("SDO request", 0x601, 0x67F, frozenset({8})),
    ("heartbeat", 0x701, 0x77F, frozenset({1})),
]
NMT_COMMANDS = {0x01: "start", 0x02: "stop", 0x80: "pre-operational", 0x81: "reset node", 0x82: "reset communication"}
HEARTBEAT_STATES = {0x00: "boot-up", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}


@dataclass(frozen=True)
class Frame:
    time: float
    can_id: int
    data: bytes
    extended: bool

    @property
    def function(self) -> str | None:
        for name, first, last, _ in FUNCTIONS:
            if not self.extended and first <= self.can_id <= last:
                return name
        return None

    @property
    def node(self) -> int | None:
        return self.can_id & 0x7F if self.can_id > 0x80 else None


_LINE = re.compile(r"^\((\d+\.\d+)\) (\S+) ([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#(R|[0-9A-Fa-f]*)$")


def parse_candump(text: str) -> list[Frame]:
    """``candump -L`` lines: ``(1690000000.123456) vcan0 185#4006000000000000``."""
    frames = []
    for line in text.splitlines():
        match = _LINE.match(line.strip())
        assert match, f"not a candump -L line: {line!r}"
        stamp, _, can_id, data = match.groups()
        assert data != "R", f"a remote frame (CiA 301 has none here): {line!r}"
        frames.append(Frame(float(stamp), int(can_id, 16), bytes.fromhex(data), len(can_id) == 8))
    return frames


def cia301_violations(frames: list[Frame], nmt_master: int | None = None) -> list[str]:
    """Every way the frames break the table above, the heartbeat and NMT rules, and boot-up order.

    The boot-up protocol is an NMT slave's: ``nmt_master``, the node id whose heartbeat the NMT
    master produces, is not held to "boot-up before the first heartbeat".
    """
    problems = []
    bootup_pending: dict[int, str] = {}  # node -> why its next 0x700 frame must be a boot-up
    seen_from: set[int] = set()
    for number, frame in enumerate(frames):
        where = f"frame {number} ({frame.can_id:03X}#{frame.data.hex().upper()})"
        function = frame.function
        if function is None:
            problems.append(f"{where}: COB-ID in no CiA 301 function code range")
            continue
        allowed = next(lengths for name, _, _, lengths in FUNCTIONS if name == function)
        if len(frame.data) not in allowed:
            problems.append(f"{where}: {function} with DLC {len(frame.data)} (CiA 301: {sorted(allowed)})")
            continue
        if function == "NMT":
            command, node = frame.data
            if command not in NMT_COMMANDS or node > 127:
                problems.append(f"{where}: NMT command 0x{command:02X} to node {node}")
            elif command in (0x81, 0x82):
                for target in [node] if node else list(seen_from):
                    bootup_pending[target] = f"after the NMT {NMT_COMMANDS[command]} in frame {number}"
        elif function == "heartbeat":
            node, state = frame.node, frame.data[0] & 0x7F
            if state not in HEARTBEAT_STATES:
                problems.append(f"{where}: heartbeat state 0x{state:02X}")
            if node not in seen_from and state != 0x00 and node != nmt_master:
                problems.append(f"{where}: node {node}'s first heartbeat comes before any boot-up")
            if node in bootup_pending and state != 0x00:
                problems.append(f"{where}: node {node} sends a heartbeat before its boot-up "
                                f"{bootup_pending[node]}")
            if state == 0x00:
                bootup_pending.pop(node, None)
            seen_from.add(node)
    return problems


class Candump:
    """``candump -L CHANNEL`` writing into a file, read back and parsed."""

    def __init__(self, channel: str, path: Path) -> None:
        self.channel = channel
        self.path = path
        self._file = path.open("w")
        self.popen = subprocess.Popen(["stdbuf", "-oL", "candump", "-L", channel], stdout=self._file,
                                      stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + ANSWER_S
        while MARKER not in self.path.read_text():  # candump shows nothing of when it is ready
            assert self.popen.poll() is None, f"candump ended: {self.popen.stderr.read()}"
            assert time.monotonic() < deadline, "candump saw no marker frame"
            cansend(channel, MARKER)
            time.sleep(0.05)  # polling a file another process writes, not synchronisation

    def frames(self) -> list[Frame]:
        text = self.path.read_text()
        lines = [line for line in text.splitlines() if line.strip() and not line.endswith(f" {MARKER}")]
        return parse_candump("\n".join(lines[:-1] if not text.endswith("\n") else lines))

    def wait_for(self, matches, timeout: float, since: int = 0) -> Frame | None:
        deadline = time.monotonic() + timeout
        while True:
            frames = self.frames()
            for frame in frames[since:]:
                if matches(frame):
                    return frame
            if time.monotonic() > deadline:
                return None
            time.sleep(0.05)  # polling a file another process writes, not synchronisation

    def mark(self) -> int:
        return len(self.frames())

    def stop(self) -> list[Frame]:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
            try:
                self.popen.wait(5 * FACTOR)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        self._file.close()
        return self.frames()


def cansend(channel: str, frame: str) -> None:
    subprocess.run(["cansend", channel, frame], check=True, timeout=10 * FACTOR)


HOW_TO_GET_CAN_UTILS = "apt-get install --no-install-recommends can-utils (.ci/run and tools/vcan-vm do)"


@pytest.fixture
def candump(vcan_channel: str, tmp_path: Path, require_tool):
    for tool in ("candump", "cansend"):
        require_tool(tool, HOW_TO_GET_CAN_UTILS)
    dump = Candump(vcan_channel, tmp_path / "candump.log")
    yield dump
    dump.stop()


def test_the_cia301_checker_catches_what_it_must():
    good = parse_candump("(1.0) vcan0 701#00\n(1.1) vcan0 701#7F\n(1.2) vcan0 080#\n(1.3) vcan0 181#4006")
    assert cia301_violations(good) == []
    assert cia301_violations(parse_candump("(1.0) vcan0 77F#05"), nmt_master=127) == []
    for text, words in [
        ("(1.0) vcan0 701#7F", "before any boot-up"),
        ("(1.0) vcan0 701#00\n(1.1) vcan0 281#", "TPDO2 with DLC 0"),
        ("(1.0) vcan0 000#0101\n(1.1) vcan0 080#00", "SYNC with DLC 1"),
        ("(1.0) vcan0 081#1023", "EMCY with DLC 2"),
        ("(1.0) vcan0 701#00\n(1.1) vcan0 000#8101\n(1.2) vcan0 701#7F", "before its boot-up after the NMT reset node"),
        ("(1.0) vcan0 701#00\n(1.1) vcan0 701#09", "heartbeat state 0x09"),
        ("(1.0) vcan0 780#00", "no CiA 301 function code range"),
    ]:
        problems = cia301_violations(parse_candump(text))
        assert any(words in problem for problem in problems), (text, problems)


def _bench_config(tmp_path: Path, channel: str) -> Path:
    """The packaged bench config on SocketCAN, its periods scaled by the time factor."""
    text = (REPO / "carts" / "configs" / "diff_drive.bench.toml").read_text()
    simulator_bus = 'bus = { interface = "virtual", channel = "diff-drive-bench" }'
    cart_bus = 'bus = { interface = "${can.interface}", channel = "${can.channel}" }'
    assert text.count(simulator_bus) == 1 and text.count(cart_bus) == 1
    socketcan = f'bus = {{ interface = "socketcan", channel = "{channel}" }}'
    text = text.replace(simulator_bus, socketcan).replace(cart_bus, socketcan)
    text = re.sub(r"^(heartbeat_timeout_ms = .*)$", r"\1\ncontroller_heartbeat_timeout_ms = 500", text,
                  flags=re.MULTILINE)  # the drives' watch on the controller (0x1016), the default
    for key in ("heartbeat_period_ms", "heartbeat_timeout_ms", "controller_heartbeat_ms", "period_ms",
                "follow_timeout_ms", "controller_heartbeat_timeout_ms"):
        text = re.sub(rf"^{key} = (\d+)", lambda m: f"{m.group(0).split('=')[0]}= {round(int(m.group(1)) * FACTOR)}",
                      text, flags=re.MULTILINE)
    text = re.sub(r"^at_s = ([\d.]+)", lambda m: f"at_s = {float(m.group(1)) / 20.0 * FACTOR}", text, flags=re.MULTILINE)
    text = re.sub(r"^\[bench\]\n", "[loops.Control]\n" f"interval_ms = {round(20 * FACTOR)}\n"
                  "[loops.Battery]\n" f"interval_ms = {round(200 * FACTOR)}\n"
                  "[loops.Diagnostics]\n" f"interval_ms = {round(1000 * FACTOR)}\n\n[bench]\n", text,
                  flags=re.MULTILINE)
    # The simulators run in the cart's process, on their own SocketCAN socket: in the emulated VM
    # a child process needs about as long as the bench waits for it (20 s) just to import.
    text = text.replace('simulators_in = "auto"', 'simulators_in = "cart"')
    path = tmp_path / "diff_drive.vcan.toml"
    path.write_text(text)
    return path


@pytest.mark.vcan
@pytest.mark.timeout(240)
def test_a_bench_run_on_vcan0_is_cia301_frame_by_frame(candump, vcan_channel, tmp_path):
    config = _bench_config(tmp_path, vcan_channel)
    started = time.monotonic()
    result = subprocess.run(
        [sys.executable, "-m", "ladder", "bench", "diff_drive", "--config", str(config),
         "--duration", str(1.0 * FACTOR), "--no-dashboard"],
        cwd=REPO, capture_output=True, text=True, timeout=200,
    )
    took = time.monotonic() - started
    frames = candump.stop()
    assert result.returncode == 0, f"{result.stdout[-2000:]}\n{result.stderr[-3000:]}"
    counts = Counter(frame.function for frame in frames)
    print(f"bench on {vcan_channel}: {took:.0f} s, {len(frames)} frames: "
          + ", ".join(f"{name} {count}" for name, count in sorted(counts.items()))
          + "; EMCY " + " ".join(f"{f.can_id:03X}#{f.data.hex().upper()}" for f in frames if f.function == "EMCY"))
    # The controller, a heartbeat producer too, is held to the boot-up rule like every node.
    assert cia301_violations(frames) == []
    # The run did what a bench does: configured the nodes by SDO, started them, synchronised
    # PDOs; each node booted first, the drives then reported OPERATIONAL in their heartbeats (the
    # BMS is watched by its TPDO, with no heartbeat asked for) and every node sent its TPDO1.
    for function in ("NMT", "SYNC", "SDO request", "SDO response", "TPDO1", "RPDO1", "heartbeat"):
        assert counts[function], (function, counts)
    for node in (1, 2, 10):
        states = [f.data[0] for f in frames if f.function == "heartbeat" and f.node == node]
        assert states[:1] == [0x00], (node, states)
        assert node == 10 or 0x05 in states, (node, states)
        assert any(f.can_id == 0x180 + node for f in frames), node
    # One heartbeat stream per node: two heartbeats of one state are a producer period apart
    # (one sent at once on a change of state, as CANopenNode does, is allowed).
    period_s = 0.1 * FACTOR  # heartbeat_period_ms of the config, scaled
    for node in (1, 2):
        beats = [f for f in frames if f.function == "heartbeat" and f.node == node]
        close = [(earlier.time, round((later.time - earlier.time) * 1000, 1))
                 for earlier, later in zip(beats, beats[1:])
                 if earlier.data == later.data != b"\x00" and later.time - earlier.time < 0.35 * period_s]
        assert close == [], f"node {node}: heartbeats closer than a period (at, ms apart): {close}"


@pytest.mark.vcan
@pytest.mark.timeout(240)
def test_cansend_drives_the_simulated_drives_nmt_state_seen_in_its_heartbeat(candump, vcan_channel):
    node = 5
    heartbeat = 0x700 + node

    def heartbeat_shows(state: int, since: int) -> Frame | None:
        return candump.wait_for(lambda f: f.can_id == heartbeat and f.data == bytes([state]), ANSWER_S, since)

    mark = candump.mark()
    simulator = start_ready_process(
        [PYTHON, "-m", "drivers.canopen.sim", "--interface", "socketcan", "--channel", vcan_channel,
         "--drive", str(node)],
        cwd=REPO, name="simulated drive", stdin=subprocess.PIPE, timeout=60,
    )
    try:
        assert heartbeat_shows(0x00, mark), "no boot-up"
        period = round(100 * FACTOR)
        cansend(vcan_channel, f"{0x600 + node:03X}#2B171000{period & 0xFF:02X}{period >> 8:02X}0000")  # 0x1017
        assert candump.wait_for(lambda f: f.can_id == 0x580 + node and f.data[:4] == bytes.fromhex("60171000"),
                                ANSWER_S, mark), "no SDO download answer"
        assert heartbeat_shows(0x7F, mark), "no PRE-OPERATIONAL heartbeat"

        mark = candump.mark()
        cansend(vcan_channel, f"000#02{node:02X}")  # NMT stop node 5
        assert heartbeat_shows(0x04, mark), "no STOPPED heartbeat"
        silent_from = candump.mark()
        cansend(vcan_channel, f"{0x600 + node:03X}#4041600000000000")  # SDO upload 0x6041
        cansend(vcan_channel, "080#")  # SYNC
        time.sleep(SILENCE_S)  # a window in which nothing but heartbeats may come, not synchronisation
        from_node = [f for f in candump.frames()[silent_from:]
                     if f.node == node and f.function in ("SDO response", "EMCY", "TPDO1", "TPDO2", "TPDO3", "TPDO4")]
        assert from_node == [], "in STOPPED the drive sent more than its heartbeat"

        mark = candump.mark()
        cansend(vcan_channel, f"000#01{node:02X}")  # NMT start node 5
        assert heartbeat_shows(0x05, mark), "no OPERATIONAL heartbeat"
        mark = candump.mark()
        cansend(vcan_channel, "080#")
        tpdo = candump.wait_for(lambda f: f.can_id == 0x180 + node, ANSWER_S, mark)
        assert tpdo is not None and len(tpdo.data) == 6  # statusword + velocity actual; TPDO2-4 map nothing
        simulator.popen.stdin.write(f"fault {node}\n")
        simulator.popen.stdin.flush()
        emcy = candump.wait_for(lambda f: f.can_id == 0x80 + node, ANSWER_S, mark)
        assert emcy is not None and emcy.data[:2] == bytes.fromhex("1023")  # 0x2310 overcurrent

        mark = candump.mark()
        cansend(vcan_channel, f"000#81{node:02X}")  # NMT reset node 5
        bootup = candump.wait_for(lambda f: f.can_id == heartbeat, ANSWER_S, mark)
        assert bootup is not None and bootup.data == b"\x00", bootup
        frames = candump.stop()
        print(f"cansend NMT on node {node}: {len(frames)} frames, heartbeat states "
              + " ".join(f"{f.data[0]:02X}" for f in frames if f.can_id == heartbeat))
        assert cia301_violations(frames) == []
        assert "ok fault 5" in simulator.lines
    finally:
        simulator.stop()


@pytest.mark.vcan
@pytest.mark.timeout(240)
def test_a_recorded_bench_run_on_vcan0_logs_the_frames_candump_saw(candump, vcan_channel, tmp_path):
    """``--record``'s CAN log (its own listening socket) against can-utils' candump on the same
    channel: the same frames in the same order, the kernel's periodic controller heartbeat among
    them, and every one marked as sent from this machine (the simulators run here too)."""
    import can

    config = _bench_config(tmp_path, vcan_channel)
    result = subprocess.run(
        [sys.executable, "-m", "ladder", "bench", "diff_drive", "--config", str(config),
         "--duration", str(1.0 * FACTOR), "--no-dashboard", "--record", str(tmp_path / "run.mcap")],
        cwd=REPO, capture_output=True, text=True, timeout=200,
    )
    seen = candump.stop()
    assert result.returncode == 0, f"{result.stdout[-2000:]}\n{result.stderr[-3000:]}"
    logged = list(can.LogReader(tmp_path / f"run.{vcan_channel}.log"))
    assert logged and not any(frame.is_rx for frame in logged)
    ours = Counter((frame.arbitration_id, bytes(frame.data)) for frame in logged)
    theirs = Counter((frame.can_id, frame.data) for frame in seen)
    # Every frame of the log is one candump saw. candump ran longer: it also saw the nodes'
    # boot-ups and heartbeats before the cart opened its bus and after it closed it, nothing else.
    assert not ours - theirs, ours - theirs
    extra = theirs - ours
    assert all(can_id in (0x701, 0x702, 0x70A) for can_id, _ in extra), extra
    assert sum(extra.values()) <= 12, extra
    times = [frame.timestamp for frame in logged]
    assert times == sorted(times)
    assert any(frame.arbitration_id == 0x77F for frame in logged)  # sent by the kernel's BCM
