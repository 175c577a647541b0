"""Where the reference cart's Control tick spends its lateness and its operation time.

Runs ``ladder bench diff_drive`` (simulators in their own process, as a user runs it) once per
variant, each in a child process of its own, and records every Control tick: its lateness, its
wall time, the Control thread's own CPU time in it (the rest of the wall time is waiting: for the
GIL held by another thread, or for a CPU), and every pause of the cyclic garbage collector (in any
thread). It then prints, per variant:

- lateness and operation p50/p99/max, and the operation's own CPU and waiting p99;
- the collector's pauses (count, p99, max, per generation) and how many of the late ticks
  (lateness over ``--late-ms``) and slow operations (over ``--slow-ms``) overlap one;
- with ``--py-spy``: the share of GIL-holding samples per thread and the Control thread's
  hottest frames (py-spy's ``--gil`` sampling of the default variant).

Variants: ``default`` (what ``ladder bench`` does), ``gc-off`` (the collector disabled after
``init()``), ``gc-frozen`` (``gc.freeze()`` after ``init()``, the collector left on),
``switch-5ms`` (the interpreter's switch interval at its 5 ms default instead of the ``ladder``
command's 0.5 ms). A benchmark prints; it gates nothing. Run it on a quiet machine:

    .venv/bin/python benchmarks/profile_control_tick.py [--seconds 20] [--rounds 2] [--py-spy]
"""

from __future__ import annotations

import argparse
import collections
import gc
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

VARIANTS = ("default", "gc-off", "gc-frozen", "switch-5ms")
WARMUP_S = 4.0  # ticks before this (imports, bus and drive start-up) are left out


def child(variant: str, seconds: float, out: Path, deterministic: bool = False) -> None:
    """Run the bench in this process with the tick and collector tracers, write what they saw.

    ``deterministic``: also profile the Control ticks with cProfile (their CPU by function; the
    profiler's own cost inflates the totals, the ranking stands).
    """
    import cProfile
    import pstats

    profiler = cProfile.Profile() if deterministic else None
    from ladder import cli
    from ladder.runner import LoopRunner

    ticks: list[tuple[int, int, int, int]] = []  # due, started, finished ns; thread CPU ns
    pauses: list[tuple[int, int, int]] = []  # started, ended ns, generation
    pause_started: dict[int, int] = {}
    clock = time.monotonic_ns

    def on_collection(phase: str, info: dict) -> None:
        if phase == "start":
            pause_started[threading.get_ident()] = clock()
        else:
            began = pause_started.pop(threading.get_ident(), None)
            if began is not None:
                pauses.append((began, clock(), info["generation"]))

    gc.callbacks.append(on_collection)
    original_run_tick = LoopRunner.run_tick
    first_tick = threading.Event()

    def traced_run_tick(runner: LoopRunner, due_ns: int, started_ns: int) -> None:
        if runner.name != "Control":
            return original_run_tick(runner, due_ns, started_ns)
        if not first_tick.is_set():
            first_tick.set()  # init() has returned: the loops run
            if variant == "gc-off":
                gc.disable()
            elif variant == "gc-frozen":
                gc.collect()
                gc.freeze()
        cpu_before = time.thread_time_ns()
        if profiler is not None and started_ns >= keep_from:
            profiler.enable()
            original_run_tick(runner, due_ns, started_ns)
            profiler.disable()
        else:
            original_run_tick(runner, due_ns, started_ns)
        cpu = time.thread_time_ns() - cpu_before
        ticks.append((due_ns, started_ns, clock(), cpu))

    LoopRunner.run_tick = traced_run_tick  # type: ignore[method-assign]  # our own class, a benchmark's probe
    switch = "0.005" if variant == "switch-5ms" else "0.0005"
    began = clock()
    keep_from = began + int(WARMUP_S * 1e9)
    code = cli.main(["--log-level", "warning", "--switch-interval", switch, "bench", "diff_drive",
                     "--duration", str(WARMUP_S + seconds), "--no-dashboard"])
    if code != 0:
        raise SystemExit(f"ladder bench diff_drive ended with {code}")
    if profiler is not None:
        kept = sum(1 for tick in ticks if tick[0] >= keep_from) or 1
        statistics_by_function = pstats.Stats(profiler).stats  # type: ignore[attr-defined]
        rows = sorted(((own, total, calls, function) for function, (_, calls, own, total, _)
                       in statistics_by_function.items()), reverse=True)[:25]
        print(f"Control tick CPU by function (cProfile, {kept} ticks; us per tick, own / with callees, calls per tick):")
        for own, total, calls, (filename, line, name) in rows:
            where = f"{Path(filename).name}:{line} {name}" if line else name
            print(f"  {1e6 * own / kept:7.1f} {1e6 * total / kept:7.1f} {calls / kept:6.1f}  {where}")
    out.write_text(json.dumps({
        "ticks": [tick for tick in ticks if tick[0] >= keep_from],
        "pauses": [pause for pause in pauses if pause[0] >= keep_from],
        "frozen": gc.get_freeze_count(),
    }))


def percentile(values: list[float], fraction: float) -> float:
    if not values:
        return 0.0
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(fraction * len(ordered)))]


def overlaps(start: int, end: int, pauses: list[tuple[int, int, int]]) -> bool:
    return any(pause_start < end and pause_end > start for pause_start, pause_end, _ in pauses)


def analyse(data: dict, late_ms: float, slow_ms: float) -> dict[str, float]:
    ticks, pauses = data["ticks"], data["pauses"]
    lateness = [(started - due) / 1e6 for due, started, _, _ in ticks]
    wall = [(finished - started) / 1e6 for _, started, finished, _ in ticks]
    cpu = [tick_cpu / 1e6 for *_, tick_cpu in ticks]
    waiting = [w - c for w, c in zip(wall, cpu)]
    late = [tick for tick, value in zip(ticks, lateness) if value > late_ms]
    slow = [tick for tick, value in zip(ticks, wall) if value > slow_ms]
    late_in_gc = sum(overlaps(due, started, pauses) for due, started, _, _ in late)
    slow_in_gc = sum(overlaps(started, finished, pauses) for _, started, finished, _ in slow)
    pause_ms = [(end - start) / 1e6 for start, end, _ in pauses]
    by_generation = collections.Counter(generation for *_, generation in pauses)
    return {
        "ticks": len(ticks),
        "late p50": percentile(lateness, 0.5), "late p99": percentile(lateness, 0.99),
        "late max": max(lateness, default=0.0),
        "op p50": percentile(wall, 0.5), "op p99": percentile(wall, 0.99), "op max": max(wall, default=0.0),
        "op cpu p99": percentile(cpu, 0.99), "op wait p99": percentile(waiting, 0.99),
        "op wait share": sum(waiting) / max(sum(wall), 1e-9),
        "gc pauses": len(pauses), "gc p99": percentile(pause_ms, 0.99), "gc max": max(pause_ms, default=0.0),
        "gc gen0": by_generation[0], "gc gen1": by_generation[1], "gc gen2": by_generation[2],
        "late ticks": len(late), "late in gc": late_in_gc,
        "slow ops": len(slow), "slow in gc": slow_in_gc,
    }


def run_variant(variant: str, seconds: float, workdir: Path, py_spy: str | None,
                deterministic: bool = False) -> tuple[dict, Path | None]:
    out = workdir / f"{variant}.json"
    process = subprocess.Popen(
        [sys.executable, __file__, "--child", variant, "--seconds", str(seconds), "--out", str(out),
         *(["--cprofile"] if deterministic else [])],
        cwd=REPO, stdout=None if deterministic else subprocess.DEVNULL,
    )
    profile = None
    if py_spy is not None:
        time.sleep(WARMUP_S)  # a benchmark's fixed warm-up before sampling, not a sync
        profile = workdir / f"{variant}.gil.txt"
        subprocess.run(
            [py_spy, "record", "--pid", str(process.pid), "--threads", "--gil", "--nonblocking",
             "--rate", "1000", "--format", "raw", "-o", str(profile), "-d", str(int(seconds - 2))],
            check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
    if process.wait(timeout=seconds + 120) != 0:
        raise SystemExit(f"variant {variant} failed")
    return json.loads(out.read_text()), profile


def gil_ranking(profile: Path) -> tuple[collections.Counter, collections.Counter]:
    """GIL-holding samples per thread, and the Control thread's deepest frames."""
    threads: collections.Counter = collections.Counter()
    control: collections.Counter = collections.Counter()
    for line in profile.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        frames = stack.split(";")
        name = frames[0].split(": ", 1)[-1]
        threads[name] += int(count)
        if name == "ladder-Control":
            names = [frame.split(" (")[0] for frame in frames[1:]]
            leaf = next((frame for frame in reversed(names) if not frame.startswith(("Thread.", "Condition.", "Event."))), "?")
            control[leaf] += int(count)
    return threads, control


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--late-ms", type=float, default=1.0)
    parser.add_argument("--slow-ms", type=float, default=0.5)
    parser.add_argument("--py-spy", action="store_true", help="also sample the GIL's holders (needs py-spy)")
    parser.add_argument("--cprofile", action="store_true",
                        help="also print the Control tick's CPU by function (cProfile, default variant, first round)")
    parser.add_argument("--child", choices=VARIANTS, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    arguments = parser.parse_args()
    if arguments.child:
        child(arguments.child, arguments.seconds, arguments.out, arguments.cprofile)
        return
    py_spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if arguments.py_spy and not Path(py_spy).exists():
        raise SystemExit("--py-spy: py-spy not found (pip install py-spy)")
    variants = arguments.variants.split(",")
    print(f"load {os.getloadavg()[0]:.2f}, {arguments.rounds} x {arguments.seconds:.0f} s per variant, "
          f"late > {arguments.late_ms} ms, slow > {arguments.slow_ms} ms")
    results: dict[str, list[dict]] = {variant: [] for variant in variants}
    with tempfile.TemporaryDirectory(prefix="profile-control-") as folder:
        for round_number in range(arguments.rounds):
            for variant in variants:
                sample = arguments.py_spy and variant == "default" and round_number == 0
                data, profile = run_variant(
                    variant, arguments.seconds, Path(folder), py_spy if sample else None,
                    deterministic=arguments.cprofile and variant == "default" and round_number == 0)
                results[variant].append(analyse(data, arguments.late_ms, arguments.slow_ms))
                if profile is not None:
                    threads, control = gil_ranking(profile)
                    total = sum(threads.values()) or 1
                    print("GIL-holding samples per thread (default variant):")
                    for name, count in threads.most_common(8):
                        print(f"  {100 * count / total:5.1f} %  {name}")
                    control_total = sum(control.values()) or 1
                    print("Control thread's frames while it holds the GIL:")
                    for frame, count in control.most_common(10):
                        print(f"  {100 * count / control_total:5.1f} %  {frame}")
    keys = list(next(iter(results.values()))[0])
    print(f"\n{'figure (ms)':<14}" + "".join(f"{variant:>22}" for variant in variants))
    for key in keys:
        cells = []
        for variant in variants:
            values = [result[key] for result in results[variant]]
            digits = 0 if isinstance(values[0], int) else 2
            cells.append(f"{statistics.median(values):.{digits}f} ({min(values):.{digits}f}-{max(values):.{digits}f})")
        print(f"{key:<14}" + "".join(f"{cell:>22}" for cell in cells))


if __name__ == "__main__":
    main()
