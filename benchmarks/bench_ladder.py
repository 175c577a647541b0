"""Timing of the Ladder runtime on this machine, each figure beside a baseline from the same run.

Prints lateness (tick start minus due time) p50/p99/max for:
  - a bare sleep-to-deadline loop at 50 Hz (the baseline) and a 50 Hz host loop alone;
  - the 50/5/1 Hz loops together with a CPU-busy fourth thread, at the default and at the
    command's thread switch interval;
  - a bare loop and a host loop at 1 kHz;
and the host's overhead per tick for a no-op operation: thread CPU time per tick against the
bare loop's, and the cost of one tick's bookkeeping measured without sleeping.

    python benchmarks/bench_ladder.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time

from ladder import CartDefinition, CartHost, LadderLogic, use_ladder_logic
from ladder.host import _set_thread_timer_slack
from ladder.runner import LoopRunner
from ladder.toasts import Toasts


def percentiles(samples_ms: list[float]) -> str:
    ordered = sorted(samples_ms)

    def at(fraction: float) -> float:
        return ordered[min(len(ordered) - 1, int(fraction * len(ordered)))]

    return f"p50 {at(0.50):6.3f}  p99 {at(0.99):6.3f}  max {ordered[-1]:7.3f} ms  (n={len(ordered)})"


def bare_loop(interval_s: float, ticks: int) -> tuple[list[float], float]:
    """Sleep to absolute deadlines; returns lateness in ms and thread CPU seconds per tick."""
    result: list[float] = []
    cpu: list[float] = []

    def run() -> None:
        _set_thread_timer_slack(1)
        origin = time.monotonic_ns()
        interval_ns = round(interval_s * 1e9)
        cpu_start = time.thread_time()
        for k in range(ticks):
            due = origin + k * interval_ns
            remaining = (due - time.monotonic_ns()) / 1e9
            if remaining > 0:
                time.sleep(remaining)
            result.append((time.monotonic_ns() - due) / 1e6)
        cpu.append((time.thread_time() - cpu_start) / ticks)

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    return result, cpu[0]


def host_loop(interval_ms: float, ticks: int) -> tuple[list[float], float]:
    """A no-op host loop; returns lateness in ms (from the host's own statistics window
    is not enough for max over all ticks, so the operation records it) and CPU per tick."""
    done = threading.Event()
    lateness: list[float] = []
    cpu: list[float] = []

    class Cart(CartDefinition):
        @use_ladder_logic(interval_ms=interval_ms)
        class Loop(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                if iteration == 0:
                    self.cpu_start = time.thread_time()
                elif iteration == ticks:
                    cpu.append((time.thread_time() - self.cpu_start) / ticks)
                    done.set()

    host = CartHost(Cart)
    host.start()
    done.wait(ticks * interval_ms / 1000 * 3 + 10)
    host.stop()
    runner = host.runners[0]
    window = runner.stats.lateness
    count = min(window.count, len(window.window))
    lateness = [value * 1000 for value in window.window[:count]]
    return lateness, cpu[0] if cpu else float("nan")


def run_queue_wait_ns() -> int:
    """How long the calling thread has waited runnable for a CPU, in total (Linux schedstat)."""
    with open(f"/proc/self/task/{threading.get_native_id()}/schedstat") as stats:
        return int(stats.read().split()[1])


def three_loops_with_busy_thread(
    seconds: float, switch_interval: float, realtime: bool = False, run_queue: list | None = None,
) -> dict[str, list[float]]:
    """Lateness (ms) of 50/5/1 Hz no-op loops beside a CPU-busy Python thread.

    ``realtime``: the Control loop asks for SCHED_FIFO. ``run_queue``: filled with one
    ``(lateness_ms, run_queue_wait_ms)`` per Control tick, the wait for a CPU since the tick before.
    """
    previous = sys.getswitchinterval()
    sys.setswitchinterval(switch_interval)
    stop_busy = threading.Event()
    control_ticks: list[tuple[int, float, int]] = []

    def busy() -> None:
        counter = 0
        while not stop_busy.is_set():
            for _ in range(1000):
                counter += 1

    class Cart(CartDefinition):
        @use_ladder_logic(interval_ms=20, realtime=realtime)
        class Control(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                if run_queue is not None:
                    control_ticks.append((iteration, self.now_ms, run_queue_wait_ns()))

        @use_ladder_logic(interval_ms=200)
        class Battery(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                pass

        @use_ladder_logic(interval_ms=1000)
        class Diagnostics(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                pass

    worker = threading.Thread(target=busy, daemon=True)
    worker.start()
    host = CartHost(Cart)
    host.start()
    stop = threading.Event()
    stop.wait(seconds)
    host.stop()
    stop_busy.set()
    worker.join()
    sys.setswitchinterval(previous)
    if run_queue is not None:
        origin_ms = host.runners[0].origin_ns / 1e6
        for (_, _, waited_before), (iteration, started_ms, waited) in zip(control_ticks, control_ticks[1:]):
            run_queue.append((started_ms - origin_ms - 20 * iteration, (waited - waited_before) / 1e6))
    result = {}
    for runner in host.runners:
        window = runner.stats.lateness
        count = min(window.count, len(window.window))
        result[runner.name] = [value * 1000 for value in window.window[:count]]
    return result


def bookkeeping_per_tick(ticks: int = 200_000) -> float:
    """Seconds per run_tick() for a no-op operation, with no sleeping."""

    class Cart(CartDefinition):
        @use_ladder_logic(interval_ms=1)
        class Loop(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                pass

    clock = time.monotonic_ns
    loop_class = Cart.Loop
    runner = LoopRunner(loop_class, loop_class.__ladder_parameters__, "Cart", Toasts(), clock)
    runner.bind(Cart())
    runner.begin(clock())
    began = time.perf_counter()
    for _ in range(ticks):
        runner.run_tick(runner.next_event_ns(), clock())
    return (time.perf_counter() - began) / ticks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each 50 Hz run")
    arguments = parser.parse_args()
    ticks_50 = int(arguments.seconds * 50)
    ticks_1k = int(arguments.seconds / 4 * 1000)

    print(f"python {sys.version.split()[0]}, switch interval {sys.getswitchinterval()} s")
    print("\n50 Hz, alone")
    bare, bare_cpu = bare_loop(0.020, ticks_50)
    print(f"  bare sleep-to-deadline   {percentiles(bare)}")
    hosted, host_cpu = host_loop(20, ticks_50)
    print(f"  ladder host              {percentiles(hosted)}")
    print(
        f"  CPU per tick: bare {bare_cpu * 1e6:.1f} us, host {host_cpu * 1e6:.1f} us, "
        f"overhead {(host_cpu - bare_cpu) * 1e6:.1f} us"
    )

    print("\n1 kHz, alone")
    bare, bare_cpu = bare_loop(0.001, ticks_1k)
    print(f"  bare sleep-to-deadline   {percentiles(bare)}")
    hosted, host_cpu = host_loop(1, ticks_1k)
    print(f"  ladder host              {percentiles(hosted)}")
    print(
        f"  CPU per tick: bare {bare_cpu * 1e6:.1f} us, host {host_cpu * 1e6:.1f} us, "
        f"overhead {(host_cpu - bare_cpu) * 1e6:.1f} us"
    )

    print(f"\n50/5/1 Hz loops with a CPU-busy fourth thread, {arguments.seconds:g} s each")
    for switch_interval in (0.005, 0.0005):
        results = three_loops_with_busy_thread(arguments.seconds, switch_interval)
        print(f"  switch interval {switch_interval * 1000:g} ms")
        for name, samples in results.items():
            print(f"    {name:<12} {percentiles(samples)}")

    print("\nhost overhead per tick, no-op operation: thread CPU per tick, median of 5 alternating")
    print("runs of 2000 ticks at 1 kHz each (single runs vary by +-20 us on this machine)")
    bare_cpus, host_cpus = [], []
    for _ in range(5):
        bare_cpus.append(bare_loop(0.001, 2000)[1])
        host_cpus.append(host_loop(1, 2000)[1])
    bare_median, host_median = statistics.median(bare_cpus), statistics.median(host_cpus)
    print(
        f"  bare {bare_median * 1e6:.1f} us, host {host_median * 1e6:.1f} us, "
        f"overhead {(host_median - bare_median) * 1e6:.1f} us"
    )

    per_tick = bookkeeping_per_tick()
    print(f"\nhost bookkeeping per tick (no sleep, no-op operation): {per_tick * 1e6:.2f} us")


if __name__ == "__main__":
    main()
