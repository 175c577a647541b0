"""The threaded host on the real clock: rates, drift, overrun policies, errors, stalls.

Margins are for a noisy 2-core machine; tight figures are in benchmarks/bench_ladder.py.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import threading
import time

import pytest

from ladder import CartDefinition, CartHost, LadderLogic, LoopState, use_ladder_logic
from ladder.runner import loop_phases_ns

pytestmark = pytest.mark.timing  # rates, lateness and drift of real threads

WAIT_S = 10.0


class TwoRates(CartDefinition):
    def init(self) -> None:
        self.battery_reached = threading.Event()

    @use_ladder_logic(interval_ms=20)
    class Control(LadderLogic["TwoRates"]):
        def operation(self, iteration: int) -> None:
            pass

    @use_ladder_logic(interval_ms=200)
    class Battery(LadderLogic["TwoRates"]):
        def operation(self, iteration: int) -> None:
            if iteration == 15:  # due 3.0 s after start
                self.cart.battery_reached.set()


def test_50_hz_and_5_hz_tick_counts_after_three_seconds():
    host = CartHost(TwoRates)
    host.start()
    try:
        assert host.cart.battery_reached.wait(WAIT_S)
        elapsed_s = (time.monotonic_ns() - host.runners[0].origin_ns) / 1e9
        stats = host.stats()
    finally:
        host.stop()
    # ticks are due at 0, T, 2T, ...: after `elapsed` s, elapsed*rate + 1 have come due
    assert abs(stats["Control"].ticks - (elapsed_s * 50 + 1)) <= 1.5, (stats["Control"].ticks, elapsed_s)
    assert abs(stats["Battery"].ticks - (elapsed_s * 5 + 1)) <= 1.5, (stats["Battery"].ticks, elapsed_s)
    # "queue" never skips. An empty operation overruns only when the thread woke a whole interval
    # late, which a loaded 2-core CI machine does now and then; the tight figures are benchmarks.
    assert stats["Control"].skipped == 0
    assert stats["Control"].overruns <= stats["Control"].ticks // 10, stats["Control"]
    assert 40 <= stats["Control"].tick_rate_hz <= 60


def test_loop_phases_spread_the_slower_loops_across_the_fastest_interval():
    milliseconds = 1_000_000
    # 50/5/1 Hz: the 5 Hz loop a third of the way into the 20 ms interval, the 1 Hz two thirds
    assert loop_phases_ns([20 * milliseconds, 200 * milliseconds, 1000 * milliseconds]) == [
        0, 20 * milliseconds // 3, 40 * milliseconds // 3]
    # order by interval, then by declaration: a slower loop declared first still comes later
    assert loop_phases_ns([200 * milliseconds, 20 * milliseconds]) == [10 * milliseconds, 0]
    assert loop_phases_ns([20 * milliseconds, 20 * milliseconds]) == [0, 10 * milliseconds]
    assert loop_phases_ns([7]) == [0]
    assert loop_phases_ns([]) == []


@pytest.mark.timeout(30)
def test_the_slower_loop_ticks_between_the_fast_loops_ticks_not_with_them():
    before_start = time.monotonic_ns()
    host = CartHost(TwoRates)
    host.start()
    try:
        assert host.cart.battery_reached.wait(WAIT_S)
    finally:
        host.stop()
    control, battery = host.runners
    assert control.origin_ns > before_start  # the first tick is due after the threads exist
    # half of Control's 20 ms: as 200 ms is a multiple of 20, every Battery tick is due 10 ms off one
    assert battery.origin_ns - control.origin_ns == 10_000_000


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_no_drift_over_sixty_seconds():
    class Cart(CartDefinition):
        def init(self) -> None:
            self.done = threading.Event()
            self.started_ns: list[int] = []

        @use_ladder_logic(interval_ms=20)
        class Control(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                self.cart.started_ns.append(time.monotonic_ns())
                if iteration == 3000:
                    self.cart.done.set()

    host = CartHost(Cart)
    host.start()
    try:
        assert host.cart.done.wait(90)
    finally:
        host.stop()
    origin = host.runners[0].origin_ns
    # tick 3000 is due at exactly 60 s: the ticks around it may be late by the wake-up latency,
    # never by an accumulated error (a single late wake under load is not drift: take a median)
    lateness = [(t - origin) / 1e6 - 20 * k for k, t in enumerate(host.cart.started_ns[:3001])]
    assert lateness[3000] >= 0, lateness[3000]
    last_second_median = sorted(lateness[2950:3001])[25]
    assert 0 <= last_second_median < 5, last_second_median
    first_minute_half = sorted(lateness[:1500])[750]
    second_minute_half = sorted(lateness[1500:3001])[750]
    assert abs(second_minute_half - first_minute_half) < 1.0


def run_overrun_case(overrun):
    """20 ms loop whose tick 5 (due at 100 ms) takes 110 ms: ticks due 120..200 are missed."""

    class Cart(CartDefinition):
        def init(self) -> None:
            self.done = threading.Event()
            self.starts: list[tuple[int, int]] = []

        @use_ladder_logic(interval_ms=20, overrun=overrun)
        class Control(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                self.cart.starts.append((iteration, time.monotonic_ns()))
                if iteration == 5:
                    time.sleep(0.110)  # the overrun under test, not synchronisation
                if len(self.cart.starts) == 14:
                    self.cart.done.set()

    host = CartHost(Cart)
    host.start()
    try:
        assert host.cart.done.wait(WAIT_S)
    finally:
        host.stop()
    origin = host.runners[0].origin_ns
    starts_ms = [(t - origin) / 1e6 for _i, t in host.cart.starts]
    return host.stats()["Control"], starts_ms


def test_overrun_queue_runs_every_missed_tick_back_to_back():
    stats, starts_ms = run_overrun_case("queue")
    assert stats.skipped == 0 and stats.overruns >= 1
    # ticks 6..10 (due 120..200) start right after tick 5 ends, around 210 ms (upper bounds
    # leave room for a late wake on a loaded machine)
    assert all(205 <= starts_ms[k] < 300 for k in range(6, 11)), starts_ms
    assert stats.lateness.max_ms >= 80
    assert 218 <= starts_ms[11] < 320  # tick 11 is due at 220: back on the grid


def test_overrun_skip_drops_missed_ticks_and_counts_them():
    stats, starts_ms = run_overrun_case("skip")
    # The 110 ms tick drops the five ticks due 120..200. On a loaded machine a late wake of
    # another tick may overrun too and drop one more slot per 20 ms it is late, never fewer.
    # A late start of tick 5 itself pushes its end past 220 ms and drops that slot too.
    extra_overruns = stats.overruns - 1
    late_slots = 1 + int((starts_ms[5] - 100) // 20)
    assert stats.overruns >= 1
    assert 5 <= stats.skipped <= 5 + late_slots + 2 * extra_overruns, (stats.skipped, stats.overruns, starts_ms)
    # The next tick is the first due after the overrun (220 ms), not a late one ("queue" runs
    # tick 6, due at 120, at ~210 ms).
    assert 218 <= starts_ms[6] < 320, starts_ms


def test_overrun_bounded_catch_up_runs_at_most_n_late_ticks():
    stats, starts_ms = run_overrun_case(2)
    extra_overruns = stats.overruns - 1
    late_slots = 1 + int((starts_ms[5] - 100) // 20)
    assert 3 <= stats.skipped <= 3 + late_slots + 2 * extra_overruns, (stats.skipped, stats.overruns, starts_ms)
    assert all(205 <= starts_ms[k] < 300 for k in (6, 7)), starts_ms  # two late ticks
    assert 218 <= starts_ms[8] < 320, starts_ms  # then tick due at 220


class Faulty(CartDefinition):
    def init(self) -> None:
        self.iterations: list[tuple[int, int, str]] = []
        self.restarted = threading.Event()
        self.failures = 0

    @use_ladder_logic(interval_ms=20, resume_retry_delay=300)
    class Flaky(LadderLogic["Faulty"]):
        def operation(self, iteration: int) -> None:
            self.cart.iterations.append((iteration, time.monotonic_ns(), threading.current_thread().name))
            if iteration == 2 and self.cart.failures == 0:
                self.cart.failures += 1
                self.marker = "kept"  # the loop object survives a restart
                raise RuntimeError("drive 3 not answering")
            if self.cart.failures and iteration == 1:
                self.cart.restarted.set()

    @use_ladder_logic(interval_ms=20, resume=False)
    class Fragile(LadderLogic["Faulty"]):
        def operation(self, iteration: int) -> None:
            if iteration == 1:
                raise OSError("bus off")

    @use_ladder_logic(interval_ms=20)
    class Steady(LadderLogic["Faulty"]):
        def operation(self, iteration: int) -> None:
            pass


def test_exception_toast_log_and_restart_after_delay_with_iteration_zero(caplog):
    host = CartHost(Faulty)
    toasts = []
    toast_threads = []
    host.toasts.subscribe(lambda toast: (toasts.append(toast), toast_threads.append(threading.current_thread().name)))
    with caplog.at_level(logging.ERROR, logger="ladder"):
        host.start()
        try:
            assert host.cart.restarted.wait(WAIT_S)
            steady_before = host.stats()["Steady"].ticks
            host.toasts.flush()
        finally:
            host.stop()
    iterations = host.cart.iterations
    failed_at = next(t for i, t, _ in iterations if i == 2)
    restarted_at = next(t for k, (i, t, _) in enumerate(iterations) if i == 0 and k > 0)
    gap_ms = (restarted_at - failed_at) / 1e6
    assert 300 <= gap_ms < 450, gap_ms
    assert [i for i, _t, _n in iterations[:5]] == [0, 1, 2, 0, 1]
    assert host.runners[0].logic.marker == "kept"
    assert "Ladder broken: drive 3 not answering" in toasts
    assert all(name == "ladder-toasts" for name in toast_threads)  # off the loop threads
    record = next(r for r in caplog.records if "drive 3 not answering" in r.getMessage())
    assert record.levelno == logging.ERROR and record.exc_info[0] is RuntimeError
    stats = host.stats()
    assert stats["Flaky"].restarts == 1 and stats["Flaky"].last_error.type_name == "RuntimeError"
    # resume=False ended Fragile only; the other loops kept running
    assert stats["Fragile"].state is LoopState.ENDED and host.ended_loops == ["Fragile"]
    assert "Ladder broken: bus off" in toasts
    assert steady_before > 10 and stats["Steady"].state is LoopState.STOPPED
    assert stats["Steady"].ticks >= steady_before


def test_the_toast_thread_ends_when_the_host_stops_and_a_later_toast_starts_another():
    host = CartHost(Faulty)
    delivered: list[str] = []
    host.toasts.subscribe(lambda toast: delivered.append(toast))
    host.start()
    try:
        assert host.cart.restarted.wait(WAIT_S)
    finally:
        host.stop()
    dispatcher = host.toasts._dispatcher
    if dispatcher is not None:  # it may already have ended
        dispatcher.join(WAIT_S)
        assert not dispatcher.is_alive()
    assert host.toasts._dispatcher is None
    assert "Ladder broken: drive 3 not answering" in delivered
    host.toasts.post("after the stop")
    assert host.toasts.flush(WAIT_S) and delivered[-1] == "after the stop"
    host.toasts.release_dispatcher()


def test_a_stalled_operation_is_reported_once_while_it_still_runs():
    release = threading.Event()
    stall_seen = threading.Event()

    class Cart(CartDefinition):
        @use_ladder_logic(interval_ms=20, timeout_interval=100)
        class Stuck(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                if iteration == 1:
                    release.wait(WAIT_S)

    host = CartHost(Cart)
    toasts = []

    def on_toast(toast):
        toasts.append(toast)
        if toast.startswith("Ladder stalled"):
            stall_seen.set()

    host.toasts.subscribe(on_toast)
    host.start()
    try:
        assert stall_seen.wait(WAIT_S)
        assert host.runners[0].tick_started_ns is not None  # still inside operation()
        assert host.stats()["Stuck"].stalls == 1
        # still stuck after several more watchdog periods: no second report for the same stall
        time.sleep(0.3)  # lets the watchdog run again; nothing to wait on for "did not happen"
        assert host.stats()["Stuck"].stalls == 1
    finally:
        release.set()
        host.stop()
    stalled = [t for t in toasts if t.startswith("Ladder stalled")]
    assert len(stalled) == 1 and stalled[0].loop == "Stuck" and "timeout_interval 100 ms" in stalled[0]


def test_max_restarts_ends_the_loop_and_says_so():
    ended = threading.Event()

    class Cart(CartDefinition):
        @use_ladder_logic(interval_ms=10, resume_retry_delay=20, max_restarts=2)
        class Always(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                raise RuntimeError("always")

    host = CartHost(Cart)
    host.toasts.subscribe(lambda t: t.startswith("Ladder ended") and ended.set())
    host.start()
    try:
        assert ended.wait(WAIT_S)
        assert host.wait(WAIT_S)  # the only loop ended: the host has nothing left running
    finally:
        host.stop()
    stats = host.stats()["Always"]
    assert stats.state is LoopState.ENDED and stats.restarts == 2 and stats.errors == 3


def test_priority_actions_run_on_the_loop_thread_before_operation():
    class Cart(CartDefinition):
        def init(self) -> None:
            self.seen: list[tuple[str, str]] = []
            self.done = threading.Event()

        @use_ladder_logic(interval_ms=20)
        class Control(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                if self.cart.seen:
                    self.cart.seen.append(("operation", threading.current_thread().name))
                    self.cart.done.set()

    with CartHost(Cart) as host:
        loop = host.runners[0].logic
        loop.priority_actions.post(lambda: host.cart.seen.append(("low", threading.current_thread().name)), 0)
        loop.priority_actions.post(lambda: host.cart.seen.append(("high", threading.current_thread().name)), 9)
        assert host.cart.done.wait(WAIT_S)
    assert [label for label, _ in host.cart.seen[:3]] == ["high", "low", "operation"]
    assert {name for _, name in host.cart.seen} == {"ladder-Control"}


def test_init_failure_is_an_error_from_start_and_no_loop_runs():
    from ladder import CartInitError

    class Cart(CartDefinition):
        def init(self) -> None:
            self.half_open = True
            raise TimeoutError("node 5 never booted")

        def shutdown(self) -> None:
            self.shut = True

        @use_ladder_logic(interval_ms=10)
        class Loop(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                raise AssertionError("must not run")

    host = CartHost(Cart)
    with pytest.raises(CartInitError, match="node 5 never booted"):
        host.start()
    assert host.cart.shut and host.stats()["Loop"].ticks == 0
    host.stop()


def test_stop_waits_for_the_running_tick_and_calls_shutdown_once():
    in_tick = threading.Event()

    class Cart(CartDefinition):
        def init(self) -> None:
            self.events: list[str] = []

        def shutdown(self) -> None:
            self.events.append("shutdown")

        @use_ladder_logic(interval_ms=20)
        class Slow(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                if iteration == 2:
                    in_tick.set()
                    time.sleep(0.2)  # a long tick that stop() must wait for
                    self.cart.events.append("tick finished")

    host = CartHost(Cart)
    host.start()
    assert in_tick.wait(WAIT_S)
    host.stop()
    host.stop()
    assert host.cart.events == ["tick finished", "shutdown"]
    assert host.stats()["Slow"].state is LoopState.STOPPED


def _capability_dropper() -> list[str] | None:
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        return None
    return [setpriv, "--inh-caps=-all", "--bounding-set=-sys_nice", "--"]


def test_realtime_refused_is_said_once_and_the_loop_runs_on():
    """Runs a cart without CAP_SYS_NICE (as a non-root user would be) in a child process."""
    dropper = _capability_dropper() if os.geteuid() == 0 else []
    if dropper is None:
        pytest.skip("setpriv (util-linux) is needed to drop CAP_SYS_NICE as root")
    script = r"""
import logging, threading, sys
logging.basicConfig(level=logging.WARNING, stream=sys.stdout, format="%(levelname)s %(message)s")
from ladder import CartDefinition, CartHost, LadderLogic, use_ladder_logic
done = threading.Event()
class Cart(CartDefinition):
    @use_ladder_logic(interval_ms=10, realtime=True)
    class Fast(LadderLogic["Cart"]):
        def operation(self, iteration):
            if iteration == 20:
                done.set()
host = CartHost(Cart)
toasts = []
host.toasts.subscribe(toasts.append)
host.start()
ok = done.wait(10)
host.stop()
print("TICKS", host.stats()["Fast"].ticks, "DONE", ok)
print("REALTIME", host.stats()["Fast"].realtime)
print("TOASTS", len([t for t in toasts if "realtime" in t]))
"""
    result = subprocess.run(
        [*dropper, sys.executable, "-c", script], capture_output=True, text=True, timeout=30
    )
    assert result.returncode == 0, result.stderr
    output = result.stdout
    if "REALTIME SCHED_FIFO" in output:
        pytest.skip("this machine grants SCHED_FIFO even without CAP_SYS_NICE")
    assert "DONE True" in output
    assert output.count("asked for realtime scheduling") == 1
    assert "REALTIME refused" in output and "TOASTS 1" in output


def test_realtime_granted_where_permitted():
    class Cart(CartDefinition):
        def init(self) -> None:
            self.policy = None
            self.done = threading.Event()

        @use_ladder_logic(interval_ms=10, realtime=True)
        class Fast(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                self.cart.policy = os.sched_getscheduler(0)
                self.cart.done.set()

    with CartHost(Cart) as host:
        assert host.cart.done.wait(WAIT_S)
    realtime = host.stats()["Fast"].realtime
    if realtime.startswith("refused"):
        pytest.skip(f"SCHED_FIFO not permitted here: {realtime}")
    assert host.cart.policy == os.SCHED_FIFO and realtime == "SCHED_FIFO priority 10"
