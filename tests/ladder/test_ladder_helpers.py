"""Each helper's contract row, on the stepped clock (10 ms ticks at 0, 10, 20, ... ms)."""

from __future__ import annotations

import threading
from typing import Any

from ladder import CartDefinition, LadderLogic, use_ladder_logic
from ladder.testing import SteppedHost


def signal_schedule(*spans: tuple[float, float]):
    """A signal true on [start, end) for each span, as a function of time in ms."""
    return lambda now: any(start <= now < end for start, end in spans)


class TestTriggerOnce:
    def test_fires_once_when_held_for_the_time_inclusive(self, scripted):
        fired: list[float] = []
        active = signal_schedule((20, 100))
        host = scripted(
            lambda loop, _i: loop.trigger_once(
                active(loop.now_ms), 30, lambda: fired.append(loop.now_ms)
            )
        )
        host.advance(200)
        assert fired == [50.0]  # began at 20, held 30 ms on the tick at 50
        by_time = host.cart.by_time()
        assert by_time[50.0] is True and by_time[60.0] is False

    def test_re_arms_when_the_signal_drops(self, scripted):
        fired: list[float] = []
        active = signal_schedule((0, 50), (100, 200))
        host = scripted(
            lambda loop, _i: loop.trigger_once(active(loop.now_ms), 20, lambda: fired.append(loop.now_ms))
        )
        host.advance(300)
        assert fired == [20.0, 120.0]

    def test_a_signal_shorter_than_the_time_never_fires(self, scripted):
        fired: list[float] = []
        active = signal_schedule((0, 30), (50, 70))
        host = scripted(
            lambda loop, _i: loop.trigger_once(active(loop.now_ms), 30, lambda: fired.append(loop.now_ms))
        )
        host.advance(200)
        assert fired == []


class TestWaitSignal:
    def test_rise_returns_true_on_that_tick(self, scripted):
        sig = signal_schedule((40, 1000))
        host = scripted(lambda loop, _i: loop.wait_signal(sig(loop.now_ms), 100))
        host.advance(60)
        by_time = host.cart.by_time()
        assert [by_time[t] for t in (0.0, 10.0, 20.0, 30.0)] == [None] * 4
        assert by_time[40.0] is True
        assert by_time[50.0] is None  # a new wait began; the signal stays high: no rise

    def test_true_on_the_first_call_counts_as_a_rise(self, scripted):
        host = scripted(lambda loop, _i: loop.wait_signal(True, 100))
        host.advance(0)
        assert host.cart.by_time()[0.0] is True

    def test_timeout_returns_false_then_a_new_wait_begins(self, scripted):
        host = scripted(lambda loop, _i: loop.wait_signal(False, 30))
        host.advance(100)
        by_time = host.cart.by_time()
        # wait began at 0: False at 30; new wait from 40: False at 70; from 80: None at 100
        assert by_time[30.0] is False and by_time[70.0] is False
        assert [by_time[t] for t in (0.0, 10.0, 20.0, 40.0, 60.0, 80.0, 100.0)] == [None] * 7


class TestTriggerIfChanged:
    def test_handler_called_on_each_change_first_tick_only_records(self, scripted):
        values = {0: "a", 10: "a", 20: "b", 30: "b", 40: "c", 50: "a"}
        seen: list[Any] = []
        host = scripted(
            lambda loop, _i: loop.trigger_if_changed(lambda: values[int(loop.now_ms)], seen.append)
        )
        host.advance(50)
        assert seen == ["b", "c", "a"]
        assert [r for _t, _i, r in host.cart.results] == [False, False, True, False, True, True]


class TestFlipFlop:
    def test_cycles_values_from_the_first_call(self, scripted):
        host = scripted(lambda loop, _i: loop.flip_flop(20, ["on", "off", "blink"]))
        host.advance(130)
        assert [r for _t, _i, r in host.cart.results] == [
            "on", "on", "off", "off", "blink", "blink", "on", "on", "off", "off", "blink", "blink",
            "on", "on",
        ]

    def test_bad_arguments_are_refused(self, scripted):
        host = scripted(lambda loop, _i: loop.flip_flop(0, [1]))
        host.advance(0)
        assert "flip_flop millis must be positive" in host.stats()["Loop"].last_error.message


class TestSwitcherTrigger:
    def test_rising_edges(self, scripted):
        sig = signal_schedule((0, 20), (40, 60))
        edges: list[float] = []
        host = scripted(lambda loop, _i: loop.switcher_trigger(sig(loop.now_ms), lambda: edges.append(loop.now_ms)))
        host.advance(100)
        assert edges == [0.0, 40.0]  # already true on the first call: a rising edge

    def test_falling_edges_never_on_the_first_call(self, scripted):
        sig = signal_schedule((20, 40))
        edges: list[float] = []
        host = scripted(
            lambda loop, _i: loop.switcher_trigger(
                sig(loop.now_ms), lambda: edges.append(loop.now_ms), rising=False
            )
        )
        host.advance(100)
        assert edges == [40.0]


class TestModSignal:
    def test_debounce_with_hold(self, scripted):
        # predicate true 10..60, a 10 ms dip at 60..70, true 70..100, then false
        sig = signal_schedule((10, 60), (70, 100))
        host = scripted(lambda loop, _i: loop.mod_signal(lambda: sig(loop.now_ms), 30, 20))
        host.advance(160)
        true_times = [t for t, _i, r in host.cart.results if r]
        # true from 40 (held 30 ms since 10); the dip at 60 is shorter than the 20 ms span; false
        # once false for 20 ms since 100, i.e. at 120
        assert true_times == [40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0, 110.0]


class TestIsochronousFork:
    def test_one_at_a_time_per_call_site(self, scripted):
        release = threading.Event()
        started = threading.Event()
        runs: list[str] = []

        def work() -> None:
            runs.append(threading.current_thread().name)
            started.set()
            release.wait(5)

        host = scripted(lambda loop, _i: loop.isochronous_fork(work))
        host.advance(0)
        assert started.wait(5)
        host.advance(30)
        assert [r for _t, _i, r in host.cart.results] == [True, False, False, False]
        release.set()
        for worker in host.runners[0].logic._ladder_forks.values():
            worker.join(5)
        host.advance(10)
        assert host.cart.results[-1][2] is True
        assert all(name.startswith("ladder-fork") for name in runs)

    def test_a_failing_fork_is_reported(self):
        class ForkCart(CartDefinition):
            @use_ladder_logic(interval_ms=10)
            class Loop(LadderLogic["ForkCart"]):
                def operation(self, iteration: int) -> None:
                    if iteration == 0:
                        self.isochronous_fork(lambda: 1 / 0)

        host = SteppedHost(ForkCart)
        toasts: list[str] = []
        host.toasts.subscribe(toasts.append)
        host.start()
        host.advance(0)
        host.stop()  # waits for forks
        assert toasts == ["Ladder fork broken: division by zero"]


class TestPriorityActions:
    def test_highest_priority_first_fifo_within_priority_on_the_loop_thread(self, scripted):
        ran: list[tuple[str, str]] = []
        host = scripted(lambda loop, _i: ran.append(("operation", threading.current_thread().name)))
        loop = host.runners[0].logic

        def action(label: str):
            return lambda: ran.append((label, threading.current_thread().name))

        posted = threading.Barrier(4)

        def poster(labels: list[tuple[str, int]]) -> None:
            posted.wait(5)
            for label, priority in labels:
                loop.priority_actions.post(action(label), priority)

        low_first = [("low-1", 0), ("low-2", 0)]
        high = [("high", 5)]
        middle = [("mid-1", 1), ("mid-2", 1)]
        threads = [threading.Thread(target=poster, args=(labels,)) for labels in (low_first, high, middle)]
        for thread in threads:
            thread.start()
        posted.wait(5)
        for thread in threads:
            thread.join(5)
        host.advance(0)
        labels = [label for label, _thread in ran]
        assert labels[0] == "high"
        assert labels.index("mid-1") < labels.index("mid-2") < labels.index("low-1") < labels.index("low-2")
        assert labels[-1] == "operation"
        caller = threading.current_thread().name
        assert {thread for _label, thread in ran} == {caller}  # stepped: the loop runs on the caller

    def test_pending_actions_survive_a_restart(self):
        calls: list[str] = []

        class Cart(CartDefinition):
            @use_ladder_logic(interval_ms=10, resume_retry_delay=50)
            class Loop(LadderLogic["Cart"]):
                def operation(self, iteration: int) -> None:
                    calls.append(f"op{iteration}")
                    if len(calls) == 2:
                        self.priority_actions.post(lambda: calls.append("action"))
                        raise RuntimeError("fail after posting")

        host = SteppedHost(Cart)
        host.start()
        host.advance(80)  # failed at 10 ms, restarts at 60: ticks at 60, 70, 80
        assert calls == ["op0", "op1", "action", "op0", "op1", "op2"]


class TestDaemonVal:
    def run(self, scripted, disagree: Any, r: float = 0.5, t: float = 40):
        calls: list[tuple[float, bool]] = []

        def body(loop, _i):
            read = 5.0 if disagree(loop.now_ms) else 1.2
            return loop.daemon_val(1.0, read, r, t, lambda ok: calls.append((loop.now_ms, ok)))

        host = scripted(body)
        return host, calls

    def test_trips_only_after_t_ms_of_continuous_disagreement_and_recovers_once(self, scripted):
        host, calls = self.run(scripted, signal_schedule((20, 90)))
        host.advance(200)
        assert calls == [(60.0, False), (90.0, True)]
        results = host.cart.by_time()
        assert results[10.0] is True and results[20.0] is False and results[90.0] is True

    def test_a_short_disagreement_calls_nothing(self, scripted):
        host, calls = self.run(scripted, signal_schedule((20, 50), (60, 90)))
        host.advance(200)
        assert calls == []

    def test_one_callback_per_transition_over_repeated_trips(self, scripted):
        host, calls = self.run(scripted, signal_schedule((0, 100), (150, 300)), t=30)
        host.advance(400)
        assert calls == [(30.0, False), (100.0, True), (180.0, False), (300.0, True)]

    def test_state_is_cleared_on_restart(self):
        calls: list[tuple[float, bool]] = []

        class Cart(CartDefinition):
            @use_ladder_logic(interval_ms=10, resume_retry_delay=20)
            class Loop(LadderLogic["Cart"]):
                def operation(self, iteration: int) -> None:
                    now = self.now_ms
                    self.daemon_val(1.0, 9.0, 0.5, 30, lambda ok: calls.append((now, ok)))
                    if now == 20.0:
                        raise RuntimeError("restart mid-disagreement")

        host = SteppedHost(Cart)
        host.start()
        host.advance(100)
        # disagreement began at 0; restart at 40 (20 + 20 ms) clears it: the trip comes 30 ms
        # after the restart, not 30 ms after 0
        assert calls == [(70.0, False)]


class TestKeysAndCallSites:
    def test_one_line_in_a_loop_over_drives_needs_key(self, scripted):
        fired: list[tuple[str, float]] = []
        active = {"left": signal_schedule((0, 100)), "right": signal_schedule((30, 100))}

        def body(loop, _i):
            for name in ("left", "right"):
                loop.trigger_once(
                    active[name](loop.now_ms), 20, lambda name=name: fired.append((name, loop.now_ms)), key=name
                )

        host = scripted(body)
        host.advance(100)
        assert fired == [("left", 20.0), ("right", 50.0)]

    def test_two_lines_keep_separate_state_and_iteration_zero_clears(self, scripted):
        def body(loop, iteration):
            first = loop.flip_flop(10, [0, 1])
            second = loop.flip_flop(10, [0, 1])
            if iteration == 3 and loop.now_ms == 30.0:
                raise RuntimeError("restart")
            return first, second

        host = scripted(body)
        host.advance(200)
        results = host.cart.by_time()
        assert results[10.0] == (1, 1)
        # restarted at 130 (30 + 100 ms delay): flip_flop counts from there again
        assert results[130.0] == (0, 0) and results[140.0] == (1, 1)
