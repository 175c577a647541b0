"""The control loop's timing against everything else in the process: every row of the loop-timing
table in one run, each beside its baseline from the same run, with the spread over rounds.

Rows (each measured ``--rounds`` times, interleaved with its baseline; the median and the range
over the rounds are printed):

1. 50 Hz host alone: Control lateness p99 against a bare sleep-to-deadline thread's.
2. 1 kHz host overhead per tick: thread CPU per tick of a no-op host loop minus a bare loop's.
3. The reference cart on its bench, simulators in their own process (``ladder bench diff_drive``):
   Control lateness p99 and max against an empty 50 Hz cart run the same way (the bare max).
4. The same runs: Control operation p99 (the empty cart's is the baseline). Both also with the
   Control loop realtime (``[loops.Control] realtime = true``: SCHED_FIFO, where permitted).
5. 50/5/1 Hz loops beside a CPU-busy Python thread, at the ``ladder`` command's 0.5 ms switch
   interval: Control p99 / max, in this process and under ``ladder run`` of a cart whose
   ``init()`` starts the busy thread; baseline the same cart under ``ladder run`` without it.
   Also: how many Control ticks were over 2 ms late and how many of those had waited over 1 ms
   runnable for a CPU (Linux schedstat), and both runs again with the Control loop realtime.
6. ~1000 dashboard writes/s (a token's, from another process) for ``--seconds``: Control p99 / max
   against the same host idle, on this machine as it is ("quiet") and beside two CPU-hog
   processes ("loaded").
7. A planner (200 ms of pure-Python CPU twice a second) beside the 50 Hz Control loop: on a
   thread (``isochronous_fork``) and in the host's worker process (``process_fork``); baseline
   the loop without it.

A benchmark prints; it gates nothing. Run it on a quiet machine:

    .venv/bin/python benchmarks/bench_loop_timing.py [--rounds 3] [--seconds 10]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import urlsplit

REPO = Path(__file__).resolve().parents[1]
for folder in (REPO, REPO / "benchmarks"):
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))

from bench_cart import EMPTY_CART, run_ladder_bench  # noqa: E402
from bench_ladder import bare_loop, host_loop, three_loops_with_busy_thread  # noqa: E402

COMMAND_SWITCH_INTERVAL_S = 0.0005  # what the ladder command sets

BUSY_CART = textwrap.dedent(
    """
    import threading

    from ladder import CartDefinition, LadderLogic, use_ladder_logic


    def busy(stop):
        counter = 0
        while not stop.is_set():
            for _ in range(1000):
                counter += 1


    class BusyCart(CartDefinition):
        def init(self):
            self.stop_busy = threading.Event()
            self.worker = threading.Thread(target=busy, args=(self.stop_busy,), daemon=True)
            if self.config.get("busy", True):
                self.worker.start()

        def shutdown(self):
            self.stop_busy.set()

        @use_ladder_logic(interval_ms=20)
        class Control(LadderLogic["BusyCart"]):
            def operation(self, iteration):
                pass

        @use_ladder_logic(interval_ms=200)
        class Battery(LadderLogic["BusyCart"]):
            def operation(self, iteration):
                pass

        @use_ladder_logic(interval_ms=1000)
        class Diagnostics(LadderLogic["BusyCart"]):
            def operation(self, iteration):
                pass
    """
)

FLOOD = textwrap.dedent(
    """
    import http.client, json, sys, time
    host, port, token, seconds, rate = sys.argv[1], int(sys.argv[2]), sys.argv[3], float(sys.argv[4]), float(sys.argv[5])
    connection = http.client.HTTPConnection(host, port, timeout=10)
    statuses = {}
    began = time.monotonic()
    sent = 0
    while time.monotonic() - began < seconds:
        delay = began + sent / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)  # paced to the asked rate
        connection.request("POST", "/api/fields/v_cmd", body=json.dumps({"value": 0.1}),
                           headers={"Content-Type": "application/json", "X-Ladder-Token": token})
        reply = connection.getresponse()
        reply.read()
        statuses[reply.status] = statuses.get(reply.status, 0) + 1
        sent += 1
    print(json.dumps({"statuses": statuses, "rate": sent / (time.monotonic() - began)}))
    """
)


def p99(samples: list[float]) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]


def spread(values: list[float], digits: int = 2) -> str:
    """The median over rounds and their range."""
    if not values:
        return "-"
    return f"{statistics.median(values):.{digits}f} ({min(values):.{digits}f}-{max(values):.{digits}f})"


@contextmanager
def cpu_hogs(count: int) -> Iterator[None]:
    """``count`` CPU-bound processes beside the measurement."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        yield
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


def host_alone(rounds: int, seconds: float) -> dict[str, list[float]]:
    figures: dict[str, list[float]] = {"bare p99": [], "host p99": []}
    for _ in range(rounds):
        figures["bare p99"].append(p99(bare_loop(0.020, int(seconds * 50))[0]))
        figures["host p99"].append(p99(host_loop(20, int(seconds * 50))[0]))
    return figures


def overhead_1khz(rounds: int) -> dict[str, list[float]]:
    figures: dict[str, list[float]] = {"overhead us": []}
    for _ in range(rounds):
        bare = statistics.median(bare_loop(0.001, 2000)[1] for _ in range(3))
        hosted = statistics.median(host_loop(1, 2000)[1] for _ in range(3))
        figures["overhead us"].append((hosted - bare) * 1e6)
    return figures


def cart_on_bench(rounds: int, seconds: float, workdir: Path) -> dict[str, list[float]]:
    empty = workdir / "empty_cart.py"
    empty.write_text(EMPTY_CART)
    realtime_config = workdir / "diff_drive-realtime.bench.toml"
    realtime_config.write_text((REPO / "carts/configs/diff_drive.bench.toml").read_text()
                               + "\n[loops.Control]\nrealtime = true\n")
    figures: dict[str, list[float]] = {key: [] for key in (
        "bare p99", "bare max", "bare op p99", "cart p99", "cart max", "cart op p99",
        "rt cart p99", "rt cart max", "rt cart op p99")}
    for _ in range(rounds):
        bare = run_ladder_bench(f"{empty}:EmptyCart", seconds, workdir)
        cart = run_ladder_bench("diff_drive", seconds, workdir)
        realtime = run_ladder_bench("diff_drive", seconds, workdir, config=realtime_config)
        figures["rt cart p99"].append(realtime["late_p99_ms"])
        figures["rt cart max"].append(realtime["late_max_ms"])
        figures["rt cart op p99"].append(realtime["op_p99_ms"])
        figures["bare p99"].append(bare["late_p99_ms"])
        figures["bare max"].append(bare["late_max_ms"])
        figures["bare op p99"].append(bare["op_p99_ms"])
        figures["cart p99"].append(cart["late_p99_ms"])
        figures["cart max"].append(cart["late_max_ms"])
        figures["cart op p99"].append(cart["op_p99_ms"])
    return figures


def ladder_run_busy(seconds: float, workdir: Path, busy: bool, realtime: bool = False) -> dict:
    plugin = workdir / "busy_cart.py"
    plugin.write_text(BUSY_CART)
    config = workdir / f"busy-{busy}-{realtime}.toml"
    config.write_text(f"busy = {'true' if busy else 'false'}\n"
                      + ("[loops.Control]\nrealtime = true\n" if realtime else ""))
    summary_path = workdir / f"busy-{busy}-{realtime}.json"
    subprocess.run(
        [sys.executable, "-m", "ladder", "--log-level", "warning", "run", f"{plugin}:BusyCart",
         "--config", str(config), "--duration", str(seconds), "--summary-json", str(summary_path)],
        cwd=REPO, check=True, stdout=subprocess.DEVNULL, timeout=seconds + 60,
    )
    return json.loads(summary_path.read_text())["loops"]["Control"]["lateness"]


def busy_thread(rounds: int, seconds: float, workdir: Path) -> dict[str, list[float]]:
    """Row 5, and where its late ticks went: those over 2 ms that waited over 1 ms for a CPU."""
    figures: dict[str, list[float]] = {key: [] for key in (
        "thread p99", "thread max", "late>2ms", "of which cpu", "rt thread p99", "rt thread max",
        "run idle p99", "run idle max", "run thread p99", "run thread max", "run rt p99", "run rt max")}
    for _ in range(rounds):
        run_queue: list[tuple[float, float]] = []
        with_thread = three_loops_with_busy_thread(seconds, COMMAND_SWITCH_INTERVAL_S, run_queue=run_queue)["Control"]
        figures["thread p99"].append(p99(with_thread))
        figures["thread max"].append(max(with_thread))
        late = [waited for lateness, waited in run_queue if lateness > 2.0]
        figures["late>2ms"].append(len(late))
        figures["of which cpu"].append(sum(1 for waited in late if waited > 1.0))
        realtime = three_loops_with_busy_thread(seconds, COMMAND_SWITCH_INTERVAL_S, realtime=True)["Control"]
        figures["rt thread p99"].append(p99(realtime))
        figures["rt thread max"].append(max(realtime))
        for label, busy, realtime_run in (("run idle", False, False), ("run thread", True, False),
                                          ("run rt", True, True)):
            lateness = ladder_run_busy(seconds, workdir, busy, realtime_run)
            figures[f"{label} p99"].append(lateness["p99_ms"])
            figures[f"{label} max"].append(lateness["max_ms"])
    return figures


def dashboard_phase(seconds: float, flood_rate: float | None) -> tuple[float, float, float]:
    """Control p99 / max lateness (ms) of the example cart with its dashboard, and the writes/s
    taken, over ``seconds`` with a write flood at ``flood_rate`` (None: idle)."""
    from carts.example import ExampleCart
    from ladder import CartHost
    from ladder.dashboard import start_dashboard

    token = "bench-token"
    previous = sys.getswitchinterval()
    sys.setswitchinterval(COMMAND_SWITCH_INTERVAL_S)
    host = CartHost(ExampleCart)
    server = start_dashboard(host, ("127.0.0.1", 0), token=token)
    rate = 0.0
    try:
        host.start()
        if flood_rate is None:
            host.wait(seconds)
        else:
            address = urlsplit(server.url)
            flood = subprocess.run(
                [sys.executable, "-c", FLOOD, address.hostname, str(address.port), token, str(seconds),
                 str(flood_rate)],
                stdout=subprocess.PIPE, text=True, check=True, timeout=seconds + 60,
            )
            rate = json.loads(flood.stdout)["rate"]
        host.stop()
    finally:
        server.stop()
        host.stop()
        sys.setswitchinterval(previous)
    control = host.stats()["Control"]
    return control.lateness.p99_ms, control.lateness.max_ms, rate


def dashboard_writes(rounds: int, seconds: float, hogs: int) -> dict[str, list[float]]:
    figures: dict[str, list[float]] = {key: [] for key in (
        "idle p99", "idle max", "flood p99", "flood max", "writes/s")}
    with cpu_hogs(hogs):
        for _ in range(rounds):
            idle_p99, idle_max, _ = dashboard_phase(seconds, None)
            flood_p99, flood_max, rate = dashboard_phase(seconds, 1000.0)
            figures["idle p99"].append(idle_p99)
            figures["idle max"].append(idle_max)
            figures["flood p99"].append(flood_p99)
            figures["flood max"].append(flood_max)
            figures["writes/s"].append(rate)
    return figures


def spin(seconds: float) -> int:
    """A planner's work: pure-Python CPU for ``seconds`` (sent to the worker process by name)."""
    end = time.process_time() + seconds
    count = 0
    while time.process_time() < end:
        count += 1
    return count


def planner_phase(seconds: float, where: str | None) -> tuple[float, float, int]:
    """Control p99 / max lateness (ms) beside a 2 Hz planner run ``where`` ("thread", "process" or
    None: no planner), and the plans completed."""
    from ladder import CartDefinition, CartHost, LadderLogic, use_ladder_logic

    class PlannerCart(CartDefinition):
        def init(self) -> None:
            self.plans = 0

        def planned(self, _count: int) -> None:
            self.plans += 1

        @use_ladder_logic(interval_ms=20)
        class Control(LadderLogic["PlannerCart"]):
            def operation(self, iteration: int) -> None:
                pass

        @use_ladder_logic(interval_ms=500)
        class Planner(LadderLogic["PlannerCart"]):
            def operation(self, iteration: int) -> None:
                cart = self.cart
                if where == "thread":
                    self.isochronous_fork(lambda: cart.planned(spin(0.2)))
                elif where == "process":
                    self.process_fork(spin, 0.2, on_result=cart.planned)

    previous = sys.getswitchinterval()
    sys.setswitchinterval(COMMAND_SWITCH_INTERVAL_S)
    host = CartHost(PlannerCart)
    try:
        host.start()
        host.wait(seconds)
        host.stop()
    finally:
        host.stop()
        sys.setswitchinterval(previous)
    control = host.stats()["Control"]
    return control.lateness.p99_ms, control.lateness.max_ms, host.cart.plans


def planner(rounds: int, seconds: float) -> dict[str, list[float]]:
    figures: dict[str, list[float]] = {}
    for _ in range(rounds):
        for where in (None, "thread", "process"):
            label = where or "none"
            late_p99, late_max, plans = planner_phase(seconds, where)
            figures.setdefault(f"{label} p99", []).append(late_p99)
            figures.setdefault(f"{label} max", []).append(late_max)
            if where is not None:
                figures.setdefault(f"{label} plans", []).append(plans)
    return figures


def show(title: str, figures: dict[str, list[float]], goal: str, digits: int = 2) -> None:
    print(f"\n{title}")
    for key, values in figures.items():
        print(f"  {key:<16} {spread(values, digits)}")
    print(f"  goal: {goal}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="rounds of each row (default 3)")
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds of each run (default 10)")
    parser.add_argument("--only", nargs="+", type=int, choices=range(1, 8), default=list(range(1, 8)),
                        metavar="ROW", help="the rows to measure (1-7; 3 and 4 are one run)")
    arguments = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the refused writes' folded warnings are expected
    rows: dict[int, Callable[[Path], None]] = {}
    rounds, seconds = arguments.rounds, arguments.seconds
    print(f"python {sys.version.split()[0]} on {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.2f}; {rounds} rounds of {seconds:g} s; median (min-max) over the rounds",
          flush=True)
    rows[1] = lambda _: show("1. 50 Hz host alone: lateness p99 ms", host_alone(rounds, seconds),
                             "host p99 held near the bare loop's (0.35 vs 0.22 ms when the table was made)", 3)
    rows[2] = lambda _: show("2. 1 kHz host overhead per tick", overhead_1khz(rounds), "<= 30 us", 1)
    rows[3] = lambda workdir: show(
        "3./4. diff_drive on its bench, simulators in their own process, vs an empty 50 Hz cart (ms)",
        cart_on_bench(rounds, seconds, workdir),
        "cart p99 <= 0.5, cart max <= bare max + 1 (medians over the rounds), cart op p99 <= 0.5", 3)
    rows[5] = lambda workdir: show(
        "5. 50/5/1 Hz loops, switch 0.5 ms, with and without a CPU-busy Python thread (ms)",
        busy_thread(rounds, seconds, workdir),
             "thread p99 <= 1.0 and max <= 3, in-process and under ladder run; 'of which cpu': late ticks "
             "that waited > 1 ms for a CPU (run queue, not the GIL); rt: [loops.Control] realtime = true")
    rows[6] = lambda _: (
        show("6a. ~1000 dashboard writes/s, quiet machine (ms)", dashboard_writes(rounds, seconds, 0),
             "flood p99 <= idle p99 + 0.5, flood max <= idle max + 1"),
        show("6b. ~1000 dashboard writes/s beside two CPU-hog processes (ms)", dashboard_writes(rounds, seconds, 2),
             "flood p99 <= idle p99 + 0.5, flood max <= idle max + 1"),
    )
    rows[7] = lambda _: show(
        "7. a 2 Hz planner of 200 ms CPU beside the 50 Hz Control loop: none, thread, worker process (ms)",
        planner(rounds, seconds), "process p99 / max near none's; plans: the planner kept its rate", 2)
    with tempfile.TemporaryDirectory() as folder:
        for row in sorted(set(3 if row == 4 else row for row in arguments.only)):
            rows[row](Path(folder))
            sys.stdout.flush()


if __name__ == "__main__":
    main()
