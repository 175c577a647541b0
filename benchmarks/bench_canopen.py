"""Benchmark of the CANopen CiA 402 driver's hot path, each figure beside a baseline of the same run.

The simulated drives run in a child process (``bench.BenchPeers``, as ``ladder bench``
runs them): over SocketCAN vcan0 where it is up, else through a CAN hub on a private Unix socket
(``drivers.canhub``). CPU is ``time.thread_time()`` of the thread that does the work (user +
system), so the simulators' reactions and the GIL waits of other threads are not in it.

1. ``ticks``: per-tick CPU of ``read()`` ×N, ``write()`` ×N and ``send_sync()`` for 1, 2, 4 and 8
   drives at 50 Hz, and of the network's receive thread (TPDO dispatch) per tick. Baseline: the
   same frames raw through python-can on the same bus (N RPDOs and one SYNC sent, N TPDOs
   received and decoded, all in the loop thread), from the same simulated drives. Also the loop
   thread with the drives in this process on ``virtual`` (their reactions then share it). Raw and
   driver runs alternate for ``--rounds`` rounds; the medians over the rounds are printed, and the
   loop ratio of each round (the machine's noise, seen).
2. ``rates``: a CartHost cart whose Control loop reads, commands and writes N drives and sends
   SYNC: 8 drives at 100 Hz and 4 drives at 1 kHz. Control lateness (p50 and p99 of the runtime's
   window of 2048 ticks, sampled; the bucket of the run's histogram holding its p99; ticks later
   than 0.5 ms), the loop thread's and the processes' CPU (% of one core). Baselines:
   an empty cart at the same rate (the runtime alone) and a cart that moves the same frames raw.
3. ``latency``: UpperIO write -> the RPDO carrying it on the bus (in process, ``virtual``);
   baseline: one raw frame from one bus object to another.
4. ``enable``: SWITCH ON DISABLED -> OPERATION ENABLED in ticks and ms; baseline: one SDO write.

Run: ``.venv/bin/python benchmarks/bench_canopen.py [--only ticks rates] [--seconds 3]
[--rate-seconds 10] [--transport udp_multicast]`` (short runs: the machine is shared; the load
average is printed with each part). ``--transport udp_multicast`` (root) runs it all in a network
namespace of its own, the drives reached over python-can's udp_multicast: a second cross-process
transport beside the hub, to tell the transport's cost from the driver's.
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import struct
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from bench import BenchPeers, read_bench_settings  # noqa: E402
from drivers.base import DriveState  # noqa: E402
from drivers.canbus import CanBusSettings, open_can_bus  # noqa: E402
from drivers.canopen.cia402 import Cia402State  # noqa: E402
from drivers.canopen.drive import Cia402Drive  # noqa: E402
from drivers.canopen.network import CanOpenNetwork  # noqa: E402
from drivers.canopen.settings import CanOpenNetworkSettings, Cia402DriveSettings  # noqa: E402
from drivers.canopen.sim import SimulatedCia402Drive, Simulation  # noqa: E402
from ladder import CartDefinition, CartHost, LadderLogic, upper_io, use_ladder_logic  # noqa: E402

TICK_S = 0.02
# TPDOs and heartbeats cross two processes and a hub on a shared machine: a late one is no lost
# drive here (the supervision's per-tick cost does not depend on these numbers).
TPDO_TIMEOUT_SYNCS = 30
HEARTBEAT_TIMEOUT_MS = 1000
HEARTBEAT_PERIOD_MS = Cia402DriveSettings(node_id=1).heartbeat_period_ms  # what the driver writes to 0x1017
RAW_RPDO = struct.Struct("<Hi")  # controlword, target velocity: the drive's default RPDO1
RAW_TPDO = struct.Struct("<Hi")  # statusword, velocity actual: the drive's default TPDO1
LATE_MS = 0.5


def percentiles(values: Sequence[float]) -> str:
    ordered = sorted(values)
    p = lambda q: ordered[min(len(ordered) - 1, int(q * len(ordered)))]  # noqa: E731
    return f"p50 {p(0.5) * 1e3:7.3f} ms  p99 {p(0.99) * 1e3:7.3f} ms  max {ordered[-1] * 1e3:7.3f} ms"


def load() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} cores"


def thread_cpu(thread: threading.Thread | int) -> float:
    """CPU seconds (user + system) a thread of this process used so far."""
    ident = thread if isinstance(thread, int) else thread.ident
    return time.clock_gettime(time.pthread_getcpuclockid(ident))


def process_cpu(pid: int) -> float:
    """User + system CPU seconds of a process so far, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def notifier_thread(notifier: can.Notifier, timeout_s: float = 5.0) -> int:
    """The ident of the thread a python-can notifier delivers frames on (once one arrived)."""
    delivered = threading.Event()
    ident: list[int] = []

    def capture(_message: can.Message) -> None:
        if not ident:
            ident.append(threading.get_ident())
        delivered.set()

    notifier.add_listener(capture)
    try:
        if not delivered.wait(timeout_s):
            raise RuntimeError(f"no frame reached the notifier within {timeout_s} s")
    finally:
        notifier.remove_listener(capture)
    return ident[0]


def receive_thread(network: CanOpenNetwork) -> int:
    """The ident of the python-can notifier thread that dispatches the network's frames."""
    return notifier_thread(network.network.notifier)


# --- simulated drives in a child process --------------------------------------------------------


#: The bus between this process and the child's simulated drives: "auto" is a bench's own choice
#: (vcan0 where it is up, else the 127.0.0.1 hub); "udp_multicast" runs this benchmark in a
#: private network namespace (root) where loopback carries multicast (see ``in_namespace``).
TRANSPORT = "auto"
MULTICAST_GROUP = "239.74.163.2"
_IN_NAMESPACE = "LADDER_BENCH_IN_NETWORK_NAMESPACE"


def in_namespace(argv: list[str]) -> None:
    """Run this benchmark again in a network namespace of its own whose loopback carries
    multicast (python-can's udp_multicast between processes), and exit with its exit code."""
    if os.environ.get(_IN_NAMESPACE):
        return
    if os.geteuid() != 0:
        raise SystemExit("--transport udp_multicast needs root (a network namespace of its own)")
    setup = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec \"$@\""
    command = ["unshare", "--net", "sh", "-c", setup, "sh", sys.executable, *argv]
    os.execvpe("unshare", command, {**os.environ, _IN_NAMESPACE: "1"})


class ChildDrives:
    """``count`` simulated CiA 402 drives (nodes 1..count) in a child process, as a bench runs them."""

    def __init__(self, count: int) -> None:
        cart_config = {"can": {"bus": {"interface": "${sim.interface}", "channel": "${sim.channel}"}}}
        bus = (
            {"interface": "udp_multicast", "channel": MULTICAST_GROUP}
            if TRANSPORT == "udp_multicast"
            else {"interface": "virtual", "channel": f"bench-{uuid.uuid4().hex[:8]}"}
        )
        table = {
            "simulators_in": "auto",
            "simulator": [{"kind": "canopen", "name": "sim", "drives": list(range(1, count + 1)), "bus": bus}],
        }
        settings = read_bench_settings(table, "bench_canopen", cart_config)
        self.peers = BenchPeers(settings, cart_config, "bench_canopen").start()
        assert self.peers.child_pid is not None, self.peers.where
        self.bus = CanBusSettings(**self.peers.substitute(cart_config)["can"]["bus"])

    @property
    def pid(self) -> int:
        return self.peers.child_pid

    def stop(self) -> None:
        self.peers.stop()


def open_drives(bus: CanBusSettings, count: int) -> tuple[CanOpenNetwork, list[Cia402Drive]]:
    network = CanOpenNetwork(CanOpenNetworkSettings(bus=bus))
    network.open()
    drives = [Cia402Drive(network, Cia402DriveSettings(node_id=node, tpdo_timeout_syncs=TPDO_TIMEOUT_SYNCS,
                                                       heartbeat_timeout_ms=HEARTBEAT_TIMEOUT_MS))
              for node in range(1, count + 1)]
    for drive in drives:
        drive.open()
    return network, drives


def close_drives(network: CanOpenNetwork, drives: list[Cia402Drive]) -> None:
    for drive in drives:
        drive.close()
    network.close()


def run_ticks(ticks: int, period_s: float, body: Callable[[], Any]) -> list[float]:
    """Run ``body`` every ``period_s`` to absolute deadlines; its CPU time per tick."""
    costs = []
    next_due = time.monotonic()
    for _ in range(ticks):
        started = time.thread_time()
        body()
        costs.append(time.thread_time() - started)
        next_due += period_s
        delay = next_due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return costs


class RawFrames:
    """The frames of N drives moved raw through python-can: the cheapest way to do a tick's I/O."""

    def __init__(self, bus: can.BusABC, count: int) -> None:
        self.bus = bus
        self.count = count
        self.rpdos = [can.Message(arbitration_id=0x200 + node, data=bytes(RAW_RPDO.size), is_extended_id=False)
                      for node in range(1, count + 1)]
        self.sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
        self.received = 0
        self.latest = [(0, 0)] * (count + 1)

    def start_nodes(self) -> None:
        """Have each node send its heartbeat as the driver has it do (0x1017 written by an expedited
        SDO download, so the baseline receives the same heartbeats), NMT start all nodes (their
        default TPDO1 answers SYNC) and wait for the first TPDOs."""
        period = HEARTBEAT_PERIOD_MS.to_bytes(2, "little")
        for node in range(1, self.count + 1):
            self.bus.send(can.Message(arbitration_id=0x600 + node, data=b"\x2b\x17\x10\x00" + period + b"\x00\x00",
                                      is_extended_id=False))
            deadline = time.monotonic() + 5.0
            while True:
                message = self.bus.recv(max(0.0, deadline - time.monotonic()))
                if message is None:
                    raise SystemExit(f"raw baseline: node {node} did not answer the SDO write of 0x1017")
                if message.arbitration_id == 0x580 + node and message.data[0] == 0x60:
                    break
        self.bus.send(can.Message(arbitration_id=0x000, data=bytes([0x01, 0]), is_extended_id=False))
        deadline = time.monotonic() + 10.0
        seen: set[int] = set()
        while len(seen) < self.count:
            if time.monotonic() > deadline:
                raise SystemExit(f"raw baseline: TPDOs came from {sorted(seen)} only")
            self.bus.send(self.sync)
            message = self.bus.recv(0.05)
            while message is not None:
                if 0x181 <= message.arbitration_id <= 0x180 + self.count:
                    seen.add(message.arbitration_id)
                message = self.bus.recv(0.005)
        while self.bus.recv(0.05) is not None:
            pass

    def tick(self) -> None:
        """Everything in the calling thread: take the TPDOs that came, send the RPDOs and SYNC."""
        bus = self.bus
        high = 0x180 + self.count
        message = bus.recv(0)
        while message is not None:
            if 0x180 < message.arbitration_id <= high:
                self.latest[message.arbitration_id - 0x180] = RAW_TPDO.unpack_from(message.data)
                self.received += 1
            message = bus.recv(0)
        self.send()

    def send(self) -> None:
        bus = self.bus
        for rpdo in self.rpdos:
            RAW_RPDO.pack_into(rpdo.data, 0, 0x0F, 1000)
            bus.send(rpdo)
        bus.send(self.sync)

    def on_message_received(self, message: can.Message) -> None:
        """A python-can listener: decode a TPDO (on a notifier thread, as the driver receives)."""
        if 0x180 < message.arbitration_id <= 0x180 + self.count:
            self.latest[message.arbitration_id - 0x180] = RAW_TPDO.unpack_from(message.data)
            self.received += 1


def raw_ticks(bus_settings: CanBusSettings, count: int, ticks: int, period_s: float) -> tuple[list[float], list[float], float]:
    """The raw baseline, both ways: all in the loop thread (its cost per tick), and sending in the
    loop thread with a python-can Notifier thread receiving (loop cost per tick, receive thread
    cost per tick)."""
    bus = open_can_bus(bus_settings)
    try:
        raw = RawFrames(bus, count)
        raw.start_nodes()
        one_thread = run_ticks(ticks, period_s, raw.tick)
        if abs(raw.received / ticks - count) > 0.05 * count:
            print(f"   (raw, one thread: {raw.received / ticks:.2f} TPDOs a tick for {count} drives)")
        raw.received = 0
        notifier = can.Notifier(bus, [raw.on_message_received], timeout=1.0)
        try:
            receiver = notifier_thread(notifier)
            received_before = thread_cpu(receiver)
            sending = run_ticks(ticks, period_s, raw.send)
            receiving = (thread_cpu(receiver) - received_before) / ticks
        finally:
            notifier.stop()
        if abs(raw.received / ticks - count) > 0.05 * count:
            print(f"   (raw, notifier: {raw.received / ticks:.2f} TPDOs a tick for {count} drives)")
        return one_thread, sending, receiving
    finally:
        bus.shutdown()


@dataclass
class DriverTicks:
    loop: list[float] = field(default_factory=list)
    read: list[float] = field(default_factory=list)
    write: list[float] = field(default_factory=list)
    sync: list[float] = field(default_factory=list)
    receive_per_tick: float = 0.0


def driver_ticks(network: CanOpenNetwork, drives: list[Cia402Drive], ticks: int, period_s: float) -> DriverTicks:
    for drive in drives:
        drive.enable()
        drive.set_velocity(1000.0)
    deadline = time.monotonic() + 10.0
    while not all(drive.state is DriveState.ENABLED for drive in drives):
        if time.monotonic() > deadline:
            raise SystemExit(f"drives did not enable: {[drive.state for drive in drives]}")
        run_ticks(1, period_s, lambda: (*(d.read() for d in drives), *(d.write() for d in drives), network.send_sync()))
    result = DriverTicks()
    clock = time.thread_time

    def tick() -> None:
        started = clock()
        for drive in drives:
            drive.read()
        read_done = clock()
        for drive in drives:
            drive.write()
        write_done = clock()
        network.send_sync()
        done = clock()
        result.read.append(read_done - started)
        result.write.append(write_done - read_done)
        result.sync.append(done - write_done)

    receiver = receive_thread(network)
    received_before = thread_cpu(receiver)
    result.loop = run_ticks(ticks, period_s, tick)
    result.receive_per_tick = (thread_cpu(receiver) - received_before) / ticks
    assert all(drive.state is DriveState.ENABLED for drive in drives), [d.diagnostics() for d in drives]
    return result


def bench_tick_cpu(seconds: float, counts: Sequence[int], rounds: int) -> None:
    ticks = int(seconds / TICK_S)
    print(f"1. per-tick CPU at 50 Hz ({ticks} ticks a run, {rounds} rounds of raw then driver each), drives in a "
          f"child process; {load()}")
    print("   median over the rounds of each run's median µs per tick (rx: the receive thread's mean). raw: the")
    print(f"   same frames through python-can (the nodes' heartbeats every {HEARTBEAT_PERIOD_MS} ms too, as the "
          "driver has them")
    print("   send), sent in the loop thread and received + decoded by a python-can Notifier thread (as the")
    print("   driver does); 'raw 1 thread': also received in the loop thread, drained once a tick")
    print(f"   {'drives':>6} {'bus':>7} | {'raw':>5} {'rx':>5} {'total':>6} | {'read':>5} {'write':>5} {'sync':>5} "
          f"{'loop':>5} {'rx':>5} {'total':>6} | {'loop':>5} {'total':>5} {'loop, per round':>15} | "
          f"{'raw 1 thread':>12} | {'in-process virtual':>18}")
    print(f"   {'':>6} {'':>7} | {'raw frames':^18} | {'driver':^39} | {'driver/raw':^27} | {'':>12} | {'loop':>18}")
    median = statistics.median
    for count in counts:
        child = ChildDrives(count)
        rows: list[dict[str, float]] = []
        try:
            for _ in range(rounds):  # interleaved: a burst of load on the machine hits both alike
                one_thread, raw_loop, raw_receive = raw_ticks(child.bus, count, ticks, TICK_S)
                network, drives = open_drives(child.bus, count)
                try:
                    driven = driver_ticks(network, drives, ticks, TICK_S)
                finally:
                    close_drives(network, drives)
                rows.append({
                    "one_thread": median(one_thread), "raw": median(raw_loop), "raw_rx": raw_receive,
                    "read": median(driven.read), "write": median(driven.write), "sync": median(driven.sync),
                    "loop": median(driven.loop), "rx": driven.receive_per_tick,
                })
        finally:
            child.stop()
        virtual = median(in_process_virtual_ticks(count, ticks))
        value = {key: median(row[key] for row in rows) for key in rows[0]}
        raw_total = value["raw"] + value["raw_rx"]
        total = value["loop"] + value["rx"]
        per_round = [row["loop"] / row["raw"] for row in rows]
        us = lambda key: f"{value[key] * 1e6:5.1f}"  # noqa: E731
        print(f"   {count:>6} {child.bus.interface:>7} | {us('raw')} {us('raw_rx')} {raw_total * 1e6:6.1f} | "
              f"{us('read')} {us('write')} {us('sync')} {us('loop')} {us('rx')} {total * 1e6:6.1f} | "
              f"{value['loop'] / value['raw']:5.2f} {total / raw_total:5.2f} "
              f"{min(per_round):6.2f}..{max(per_round):<6.2f} | {value['one_thread'] * 1e6:12.1f} | {virtual * 1e6:18.1f}")
    print("   goal: driver/raw <= 1.5")


def in_process_virtual_ticks(count: int, ticks: int) -> list[float]:
    """The loop thread with the simulated drives in this process on ``virtual`` (the old bench)."""
    bus = CanBusSettings(interface="virtual", channel=f"bench-{uuid.uuid4().hex[:8]}")
    simulation = Simulation(open_can_bus(bus)).start()
    for node in range(1, count + 1):
        simulation.add(SimulatedCia402Drive(node))
    try:
        network, drives = open_drives(bus, count)
        try:
            return driver_ticks(network, drives, ticks, TICK_S).loop
        finally:
            close_drives(network, drives)
    finally:
        simulation.stop()


# --- carts at rate ---------------------------------------------------------------------------------


def rate_cart(kind: str, count: int, interval_ms: float) -> type[CartDefinition]:
    """A cart whose Control loop does nothing (``empty``), moves N drives' frames raw (``raw``), or
    reads, commands and writes N drives and sends SYNC (``driver``)."""

    class RateCart(CartDefinition):
        rpm_command = upper_io(1000.0)

        def init(self) -> None:
            self.network = None
            self.raw = None
            if kind == "empty":
                return
            bus = CanBusSettings(**self.config["bus"])
            if kind == "raw":
                self.raw_bus = open_can_bus(bus)
                self.raw = RawFrames(self.raw_bus, count)
                self.raw.start_nodes()
                return
            self.network, self.drives = open_drives(bus, count)
            for drive in self.drives:
                drive.enable()

        def shutdown(self) -> None:
            if self.network is not None:
                close_drives(self.network, self.drives)
            if self.raw is not None:
                self.raw_bus.shutdown()

        @use_ladder_logic(interval_ms=interval_ms, timeout_interval=None)
        class Control(LadderLogic["RateCart"]):
            def operation(self, iteration: int) -> None:
                cart = self.cart
                if cart.raw is not None:
                    cart.raw.tick()
                elif cart.network is not None:
                    drives = cart.drives
                    for drive in drives:
                        drive.read()
                    rpm = cart.rpm_command
                    for drive in drives:
                        drive.set_velocity(rpm)
                        drive.write()
                    cart.network.send_sync()

    RateCart.__name__ = f"{kind.capitalize()}RateCart"
    return RateCart


@dataclass
class RateRun:
    ticks: int
    window_p50_ms: list[float]
    window_p99_ms: list[float]
    late_share: float  # ticks later than LATE_MS
    p99_bucket: str  # the lateness histogram's bucket holding the p99 of the whole run, ms
    max_ms: float
    loop_percent: float
    process_percent: float
    receive_percent: float | None
    simulators_percent: float | None
    drive_states: str


def late_share(before: Sequence[int], after: Sequence[int]) -> tuple[int, float, str]:
    """Ticks between two histogram snapshots, the share of them later than LATE_MS, and the
    histogram bucket that holds their p99 (``"0.25..0.5"`` ms)."""
    from ladder.stats import HISTOGRAM_BOUNDS_S

    counts = [b - a for a, b in zip(before, after)]
    total = sum(counts)
    index = HISTOGRAM_BOUNDS_S.index(LATE_MS / 1000)
    bounds_ms = [0.0, *(bound * 1000 for bound in HISTOGRAM_BOUNDS_S), float("inf")]
    seen = 0
    bucket = "-"
    for position, count in enumerate(counts):
        seen += count
        if total and seen >= 0.99 * total:
            bucket = f"{bounds_ms[position]:g}..{bounds_ms[position + 1]:g}"
            break
    return total, (sum(counts[index + 1:]) / total if total else 0.0), bucket


def run_rate_cart(kind: str, count: int, interval_ms: float, seconds: float, child: ChildDrives | None,
                  warmup_s: float = 2.0) -> RateRun:
    config = {"bus": child.bus.to_mapping()} if child is not None else {}
    with CartHost(rate_cart(kind, count, interval_ms), config) as host:
        (runner,) = [runner for runner in host.runners if runner.name == "Control"]
        time.sleep(warmup_s)  # a benchmark's fixed warm-up (first ticks, enabling), not a sync
        cart = host.cart
        network = getattr(cart, "network", None)
        receiver = receive_thread(network) if network is not None else None
        histogram = host.stats()["Control"].lateness.histogram
        loop_cpu, own_cpu = thread_cpu(runner.thread_ident), time.process_time()
        receive_cpu = thread_cpu(receiver) if receiver else 0.0
        child_cpu = process_cpu(child.pid) if child is not None else 0.0
        started = time.monotonic()
        windows = []
        window_s = 2048 * interval_ms / 1000  # the runtime's lateness window
        end = started + seconds
        while time.monotonic() < end:
            time.sleep(min(max(window_s, 0.5), end - time.monotonic()))
            windows.append(host.stats()["Control"].lateness)
        wall = time.monotonic() - started
        loop_cpu = thread_cpu(runner.thread_ident) - loop_cpu
        own_cpu = time.process_time() - own_cpu
        receive_cpu = thread_cpu(receiver) - receive_cpu if receiver else None
        child_cpu = process_cpu(child.pid) - child_cpu if child is not None else None
        final = host.stats()["Control"]
        ticks, share, p99_bucket = late_share(histogram, final.lateness.histogram)
        states = " ".join(drive.state.value for drive in cart.drives) if network is not None else "-"
    return RateRun(
        ticks=ticks, window_p50_ms=[w.p50_ms for w in windows], window_p99_ms=[w.p99_ms for w in windows],
        late_share=share, p99_bucket=p99_bucket, max_ms=final.lateness.max_ms, loop_percent=100 * loop_cpu / wall,
        process_percent=100 * own_cpu / wall,
        receive_percent=None if receive_cpu is None else 100 * receive_cpu / wall,
        simulators_percent=None if child_cpu is None else 100 * child_cpu / wall, drive_states=states,
    )


def bench_rates(seconds: float, cases: Sequence[tuple[int, float]], repeat: int) -> None:
    print(f"2. carts at rate ({seconds:g} s each after a 2 s warm-up), drives in a child process; {load()}")
    print(f"   {'':27} {'loop %':>6} {'rx %':>5} {'cart %':>6} {'sims %':>6} | {'late p50':>8} "
          f"{'p99 (worst window)':>18} {'p99 all ticks':>13} {'>0.5 ms':>8} {'max ms':>7} {'ticks':>6}  drives")
    for count, interval_ms in cases:
        rate = 1000 / interval_ms
        goal = {(8, 10.0): "loop <= 5 % of one core", (4, 1.0): "loop <= 15 % of one core, p99 <= 0.5 ms"}
        for attempt in range(repeat):
            child = ChildDrives(count)
            try:
                rows = [("empty cart (runtime alone)", run_rate_cart("empty", 0, interval_ms, seconds, None)),
                        ("raw frames", run_rate_cart("raw", count, interval_ms, seconds, child))]
                child.stop()
                child = ChildDrives(count)
                rows.append(("driver", run_rate_cart("driver", count, interval_ms, seconds, child)))
            finally:
                child.stop()
            print(f"   {count} drives at {rate:g} Hz, run {attempt + 1}/{repeat}; {load()}; goal: "
                  f"{goal.get((count, interval_ms), '-')}")
            for label, row in rows:
                receive = "" if row.receive_percent is None else f"{row.receive_percent:5.1f}"
                sims = "" if row.simulators_percent is None else f"{row.simulators_percent:6.1f}"
                print(f"   {'  ' + label:27} {row.loop_percent:6.1f} {receive:>5} {row.process_percent:6.1f} "
                      f"{sims:>6} | {statistics.median(row.window_p50_ms):8.3f} "
                      f"{statistics.median(row.window_p99_ms):9.3f} ({max(row.window_p99_ms):6.3f}) "
                      f"{row.p99_bucket:>13} {100 * row.late_share:7.2f}% {row.max_ms:7.2f} {row.ticks:>6}  "
                      f"{row.drive_states}")


# --- latency and enable (drives in this process, virtual) ---------------------------------------


class LatencyCart(CartDefinition):
    rpm_command = upper_io(0.0)

    def init(self) -> None:
        self.network = CanOpenNetwork(CanOpenNetworkSettings(bus=CanBusSettings(**self.config["bus"])))
        self.network.open()
        self.drive = Cia402Drive(
            self.network, Cia402DriveSettings(node_id=1, tpdo_timeout_syncs=TPDO_TIMEOUT_SYNCS)
        )
        self.drive.open()
        self.drive.enable()

    def shutdown(self) -> None:
        if hasattr(self, "drive"):
            self.drive.close()
        if hasattr(self, "network"):
            self.network.close()

    @use_ladder_logic(interval_ms=20)
    class Control(LadderLogic["LatencyCart"]):
        def operation(self, iteration: int) -> None:
            drive = self.cart.drive
            drive.read()
            drive.set_velocity(self.cart.rpm_command)
            drive.write()
            self.cart.network.send_sync()


def bench_latency(samples: int) -> None:
    print(f"3. UpperIO write -> RPDO on the bus ({samples} samples, random phase)")
    settings = CanBusSettings(interface="virtual", channel=f"bench-{uuid.uuid4().hex[:8]}")
    sender, receiver = open_can_bus(settings), open_can_bus(settings)
    raw = []
    for _ in range(samples):
        started = time.perf_counter()
        sender.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        receiver.recv(1.0)
        raw.append(time.perf_counter() - started)
    sender.shutdown()
    receiver.shutdown()
    print(f"   baseline, raw frame bus to bus:   {percentiles(raw)}")

    simulation = Simulation(open_can_bus(settings)).start()
    simulation.add(SimulatedCia402Drive(1))
    listener = open_can_bus(settings)
    latencies = []
    with CartHost(LatencyCart, config={"bus": {"interface": "virtual", "channel": settings.channel}}) as host:
        for sample in range(1, samples + 1):
            time.sleep(random.uniform(0.0, TICK_S))
            while listener.recv(0) is not None:
                pass
            rpm = float(sample * 10)
            started = time.perf_counter()
            host.cart.rpm_command = rpm
            deadline = started + 1.0
            while time.perf_counter() < deadline:
                message = listener.recv(deadline - time.perf_counter())
                if message is None:
                    break
                if message.arbitration_id == 0x201 and int.from_bytes(message.data[2:6], "little", signed=True) == int(rpm):
                    latencies.append(time.perf_counter() - started)
                    break
    listener.shutdown()
    simulation.stop()
    print(f"   UpperIO -> RPDO (50 Hz loop):     {percentiles(latencies)}  "
          f"(mean {statistics.mean(latencies) * 1e3:.2f} ms; half a tick is 10 ms)")


def bench_enable(repetitions: int) -> None:
    print(f"4. enable time, SWITCH ON DISABLED -> OPERATION ENABLED ({repetitions} times)")
    settings = CanBusSettings(interface="virtual", channel=f"bench-{uuid.uuid4().hex[:8]}")
    simulation = Simulation(open_can_bus(settings)).start()
    simulation.add(SimulatedCia402Drive(1))
    network, drives = open_drives(settings, 1)
    drive = drives[0]
    node = network.remote_node(1, None)
    sdo = []
    for _ in range(50):
        started = time.perf_counter()
        node.sdo.download(0x6083, 0, (6000).to_bytes(4, "little"))
        sdo.append(time.perf_counter() - started)
    print(f"   baseline, one SDO write round trip: {percentiles(sdo)}")
    tick = lambda: (drive.read(), drive.write(), network.send_sync())  # noqa: E731
    ticks_needed, times = [], []
    for _ in range(repetitions):
        drive.disable()  # to READY TO SWITCH ON, then quick stop lands in SWITCH ON DISABLED
        run_ticks(4, TICK_S, tick)
        drive.quick_stop()
        run_ticks(4, TICK_S, tick)
        drive.read()
        assert drive.cia402_state is Cia402State.SWITCH_ON_DISABLED
        drive.enable()
        started = time.perf_counter()
        count = 0
        while drive.state is not DriveState.ENABLED and count < 50:
            run_ticks(1, TICK_S, tick)
            drive.read()
            count += 1
        times.append(time.perf_counter() - started)
        ticks_needed.append(count)
    print(f"   enable: {min(ticks_needed)}..{max(ticks_needed)} ticks; {percentiles(times)}")
    close_drives(network, drives)
    simulation.stop()


PARTS = ("ticks", "rates", "latency", "enable")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=PARTS, default=list(PARTS), help="the parts to run")
    parser.add_argument("--seconds", type=float, default=3.0, help="length of each per-tick CPU run")
    parser.add_argument("--drives", type=int, nargs="+", default=[1, 2, 4, 8], help="drive counts of part 1")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved raw/driver runs of each count in part 1")
    parser.add_argument("--rate-seconds", type=float, default=10.0, help="length of each cart run of part 2")
    parser.add_argument("--repeat", type=int, default=1, help="runs of each case of part 2")
    parser.add_argument("--samples", type=int, default=60)
    parser.add_argument("--transport", choices=("auto", "udp_multicast"), default="auto",
                        help="the bus to the child's drives: a bench's own choice (vcan0, else the "
                             "127.0.0.1 hub), or udp_multicast in a private network namespace (root)")
    arguments = parser.parse_args()
    global TRANSPORT
    TRANSPORT = arguments.transport
    if TRANSPORT == "udp_multicast":
        in_namespace(sys.argv)
    print(f"transport to the child's drives: {TRANSPORT}")
    if "ticks" in arguments.only:
        bench_tick_cpu(arguments.seconds, arguments.drives, arguments.rounds)
    if "rates" in arguments.only:
        bench_rates(arguments.rate_seconds, [(8, 10.0), (4, 1.0)], arguments.repeat)
    if "latency" in arguments.only:
        bench_latency(arguments.samples)
    if "enable" in arguments.only:
        bench_enable(10)


if __name__ == "__main__":
    main()
