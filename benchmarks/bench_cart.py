"""The differential-drive cart on its bench config: CPU, 50 Hz lateness, command response.

Three measurements, printed beside a baseline taken in the same run:

1. ``ladder bench diff_drive --duration S`` as a subprocess, twice: with the simulated CANopen
   drives and BMS in the cart's process (``simulators_in = "cart"``, on ``virtual``) and in a
   process of their own (``"auto"``: over SocketCAN vcan0 where it is up, else a hub on
   127.0.0.1). CPU % of one core of the cart's process and of the simulators' process over the
   steady part of the run (read from /proc, start-up excluded), and the Control loop's lateness
   p50/p99/max from its summary. Baseline: ``ladder bench`` of an empty 50 Hz cart (no bus, no
   simulator) for the same time.
2. Command response: in this process, the cart under ``CartHost`` with the simulated drives; the
   linear velocity command (upper IO) is stepped from 0 to 0.5 m/s and back several times, and
   the time until the simulated drives' actual velocity (read on the drive's side) reaches 90 %
   of the wheel speed asked for is recorded. The cart's acceleration limit (0.8 m/s²) sets most
   of it: the ideal ramp to 90 % takes 0.5625 s, printed as the baseline.

Run: ``.venv/bin/python benchmarks/bench_cart.py [--duration 60] [--steps 5] [--repeat 1]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BENCH_CONFIG = REPO / "carts" / "configs" / "diff_drive.bench.toml"
sys.path.insert(0, str(REPO))

from ladder.configfile import read_toml  # noqa: E402

EMPTY_CART = textwrap.dedent(
    """
    from ladder import CartDefinition, LadderLogic, use_ladder_logic

    class EmptyCart(CartDefinition):
        @use_ladder_logic(interval_ms=20)
        class Control(LadderLogic["EmptyCart"]):
            def operation(self, iteration):
                pass
    """
)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = int(fields[11]) + int(fields[12])
    return ticks / os.sysconf("SC_CLK_TCK")


def children_of(pid: int) -> list[int]:
    """The child processes of ``pid`` (the bench's simulators), from /proc."""
    children: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            children += [int(child) for child in (task / "children").read_text().split()]
        except OSError:
            continue
    return children


def run_ladder_bench(cart: str, duration: float, workdir: Path, warmup: float = 5.0,
                     config: Path | None = None) -> dict:
    """Run ``ladder bench CART`` for ``warmup + duration`` s; CPU over the last ``duration`` s."""
    summary_path = workdir / f"summary-{abs(hash((cart, config)))}.json"
    process = subprocess.Popen(
        [sys.executable, "-m", "ladder", "--log-level", "warning", "bench", cart,
         *(["--config", str(config)] if config else []),
         "--duration", str(warmup + duration), "--no-dashboard", "--summary-json", str(summary_path)],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    time.sleep(warmup)  # a benchmark's fixed warm-up (imports, bus and drive start-up), not a sync
    children = children_of(process.pid)
    cpu_start, wall_start = cpu_seconds(process.pid), time.monotonic()
    children_start = sum(cpu_seconds(child) for child in children)
    time.sleep(max(0.0, duration - 0.5))
    cpu_end, wall_end = cpu_seconds(process.pid), time.monotonic()
    children_end = sum(cpu_seconds(child) for child in children)
    _, stderr = process.communicate(timeout=duration + 60)
    if process.returncode != 0:
        raise SystemExit(f"ladder bench {cart} failed ({process.returncode}):\n{stderr}")
    summary = json.loads(summary_path.read_text())
    control = summary["loops"]["Control"]
    wall = wall_end - wall_start
    return {
        "cpu_percent": 100.0 * (cpu_end - cpu_start) / wall,
        "simulators_cpu_percent": 100.0 * (children_end - children_start) / wall if children else None,
        "ticks": control["ticks"],
        "late_p50_ms": control["lateness"]["p50_ms"],
        "late_p99_ms": control["lateness"]["p99_ms"],
        "late_max_ms": control["lateness"]["max_ms"],
        "op_p99_ms": control["duration"]["p99_ms"],
        "restarts": control["restarts"],
    }


def measure_response(steps: int) -> list[float]:
    """Seconds from a linear velocity command step to 90 % of it at the simulated wheels."""
    from bench import substitute
    from carts.diff_drive import DiffDriveCart
    from carts.common import wheel_mps_to_motor_rpm
    from drivers.canbus import CanBusSettings, open_can_bus
    from drivers.canopen.sim import SimulatedBms, SimulatedCia402Drive, Simulation
    from ladder import CartHost

    config = read_toml(str(BENCH_CONFIG))
    channel = f"bench-response-{os.getpid()}"
    config.pop("bench")
    config = substitute(config, {"can": {"interface": "virtual", "channel": channel}})
    geometry = DiffDriveCart.check_config(config, "bench").cart
    simulation = Simulation(open_can_bus(CanBusSettings(interface="virtual", channel=channel))).start()
    left = simulation.add(SimulatedCia402Drive(1))
    simulation.add(SimulatedCia402Drive(2))
    simulation.add(SimulatedBms(10))
    times: list[float] = []
    try:
        with CartHost(DiffDriveCart, config) as host:
            cart = host.cart
            deadline = time.monotonic() + 10
            while not all(drive.state.value == "enabled" for drive in (cart.left, cart.right)):
                if time.monotonic() > deadline:
                    raise SystemExit(f"the drives did not enable: {cart.drive_states!r}")
                time.sleep(0.01)  # polling a loop-owned field: there is no event to wait on
            for step in range(steps * 2):
                target_mps = 0.5 if step % 2 == 0 else 0.0
                start_rpm = left.velocity
                goal_rpm = wheel_mps_to_motor_rpm(target_mps, geometry.wheel_radius_m, geometry.gear_ratio)
                threshold = start_rpm + 0.9 * (goal_rpm - start_rpm)
                rising = goal_rpm > start_rpm
                started = time.monotonic()
                cart.linear_velocity_cmd = target_mps
                while (left.velocity < threshold) if rising else (left.velocity > threshold):
                    if time.monotonic() - started > 5:
                        raise SystemExit("the drive did not follow the command within 5 s")
                    time.sleep(0.001)  # sampling the simulated drive's state at 1 kHz
                times.append(time.monotonic() - started)
                time.sleep(0.5)  # let it settle before the next step
    finally:
        simulation.stop()
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of steady running (default 60)")
    parser.add_argument("--steps", type=int, default=5, help="command steps up (and down) for the response")
    parser.add_argument("--repeat", type=int, default=1, help="runs of each bench (their spread is printed)")
    arguments = parser.parse_args()
    rows: list[tuple[str, dict]] = []
    with tempfile.TemporaryDirectory() as folder:
        workdir = Path(folder)
        empty = workdir / "empty_cart.py"
        empty.write_text(EMPTY_CART)
        in_cart = workdir / "diff_drive.in_cart.toml"
        text = BENCH_CONFIG.read_text()
        assert 'simulators_in = "auto"' in text
        in_cart.write_text(text.replace('simulators_in = "auto"', 'simulators_in = "cart"'))
        print(f"measuring {arguments.duration:g} s each (after a 5 s warm-up) on {os.cpu_count()} cores, "
              f"load average {os.getloadavg()[0]:.2f} ...", flush=True)
        for attempt in range(arguments.repeat):
            # Interleaved, so that a change in the machine's load falls on each kind alike.
            rows.append(("baseline: empty 50 Hz cart", run_ladder_bench(f"{empty}:EmptyCart", arguments.duration, workdir)))
            rows.append(("diff_drive, simulators in cart", run_ladder_bench("diff_drive", arguments.duration, workdir,
                                                                            config=in_cart)))
            rows.append(("diff_drive, simulators own proc", run_ladder_bench("diff_drive", arguments.duration, workdir)))
    print()
    print(f"{'':34}{'CPU % 1 core':>13}{'sims %':>8}{'late p50':>10}{'p99':>8}{'max ms':>8}{'op p99':>8}"
          f"{'ticks':>7}{'restarts':>9}")
    for label, row in rows:
        simulators = "" if row["simulators_cpu_percent"] is None else f"{row['simulators_cpu_percent']:.1f}"
        print(f"{label:34}{row['cpu_percent']:>13.1f}{simulators:>8}{row['late_p50_ms']:>10.3f}{row['late_p99_ms']:>8.3f}"
              f"{row['late_max_ms']:>8.3f}{row['op_p99_ms']:>8.3f}{row['ticks']:>7}{row['restarts']:>9}")
    print("goal: <= 10 % of one core, Control lateness p99 <= 0.5 ms")
    times = measure_response(arguments.steps)
    ideal = 0.9 * 0.5 / 0.8  # 90 % of a 0.5 m/s step at the cart's 0.8 m/s² ramp
    print()
    print(f"UpperIO linear_velocity_cmd step 0 <-> 0.5 m/s -> simulated drive at 90 %, {len(times)} steps:")
    print(f"  baseline (the acceleration ramp alone): {ideal * 1000:.0f} ms")
    print(f"  measured: median {statistics.median(times) * 1000:.0f} ms, max {max(times) * 1000:.0f} ms "
          f"(median {(statistics.median(times) - ideal) * 1000:.0f} ms beyond the ramp)")


if __name__ == "__main__":
    main()
