"""The stepped host: fake-time order, error and resume rules, toasts and statistics."""

from __future__ import annotations

import logging
import time

import pytest

from ladder import CartDefinition, CartInitError, LadderLogic, LoopState, use_ladder_logic
from ladder.testing import SteppedHost


class ThreeLoops(CartDefinition):
    def init(self) -> None:
        self.log: list[tuple[float, str, int]] = []

    @use_ladder_logic(interval_ms=50)
    class Control(LadderLogic["ThreeLoops"]):
        def operation(self, iteration: int) -> None:
            self.cart.log.append((self.now_ms, "Control", iteration))

    @use_ladder_logic(interval_ms=200)
    class Battery(LadderLogic["ThreeLoops"]):
        def operation(self, iteration: int) -> None:
            self.cart.log.append((self.now_ms, "Battery", iteration))

    @use_ladder_logic(interval_ms=1000)
    class Diagnostics(LadderLogic["ThreeLoops"]):
        def operation(self, iteration: int) -> None:
            self.cart.log.append((self.now_ms, "Diagnostics", iteration))


def test_advance_runs_every_due_tick_in_due_time_then_declaration_order():
    host = SteppedHost(ThreeLoops)
    host.start()
    assert host.advance(1000) == 21 + 6 + 2
    log = host.cart.log
    assert [entry[0] for entry in log] == sorted(entry[0] for entry in log)
    assert [name for t, name, _ in log if t == 0.0] == ["Control", "Battery", "Diagnostics"]
    assert [name for t, name, _ in log if t == 1000.0] == ["Control", "Battery", "Diagnostics"]
    assert host.stats()["Control"].ticks == 21 and host.stats()["Control"].iteration == 21
    host.advance(25)
    assert host.now_ms == 1025.0 and host.stats()["Control"].ticks == 21
    host.advance(25)
    assert host.stats()["Control"].ticks == 22
    host.stop()


def test_a_loops_running_time_is_the_window_its_ticks_were_counted_in():
    host = SteppedHost(ThreeLoops)
    assert all(loop.running_s == 0.0 for loop in host.stats().values())  # no tick yet
    host.start()
    host.advance(1010)
    stats = host.stats()
    # ticks due at 0, 50, ..., 1000 ms: the window is from the first due time to the last start
    assert stats["Control"].ticks == 21 and stats["Control"].running_s == pytest.approx(1.0)
    assert stats["Battery"].running_s == pytest.approx(1.0)
    assert stats["Diagnostics"].ticks == 2 and stats["Diagnostics"].running_s == pytest.approx(1.0)
    host.stop()
    assert host.stats()["Control"].as_dict()["running_s"] == pytest.approx(1.0)  # kept after stop


def test_ten_minutes_of_loop_logic_in_well_under_a_second():
    host = SteppedHost(ThreeLoops)
    host.start()
    began = time.perf_counter()
    host.advance(10 * 60 * 1000)
    elapsed = time.perf_counter() - began
    stats = host.stats()
    assert stats["Control"].ticks == 12001 and stats["Battery"].ticks == 3001
    assert elapsed < 1.0, f"10 fake minutes took {elapsed:.2f} s"
    host.stop()


class Failing(CartDefinition):
    def init(self) -> None:
        self.iterations: list[tuple[float, int]] = []

    @use_ladder_logic(interval_ms=100, resume_retry_delay=250)
    class Flaky(LadderLogic["Failing"]):
        def operation(self, iteration: int) -> None:
            self.cart.iterations.append((self.now_ms, iteration))
            if iteration == 2:
                raise ValueError("sensor unplugged")

    @use_ladder_logic(interval_ms=100, resume=False)
    class Fragile(LadderLogic["Failing"]):
        def operation(self, iteration: int) -> None:
            if iteration == 1:
                raise KeyError("gone")


def test_exception_toast_log_restart_after_delay_with_iteration_zero(caplog):
    host = SteppedHost(Failing)
    toasts = []
    host.toasts.subscribe(toasts.append)
    host.start()
    with caplog.at_level(logging.ERROR, logger="ladder"):
        host.advance(600)
    # fails at 200 ms, restarts at 450 ms with iteration 0 on a new grid
    assert host.cart.iterations == [(0.0, 0), (100.0, 1), (200.0, 2), (450.0, 0), (550.0, 1)]
    assert "Ladder broken: sensor unplugged" in toasts
    broken = [r for r in caplog.records if "sensor unplugged" in r.getMessage()]
    assert broken and broken[0].levelno == logging.ERROR and broken[0].exc_info[0] is ValueError
    stats = host.stats()["Flaky"]
    assert stats.restarts == 1 and stats.errors == 1 and stats.state is LoopState.RUNNING
    assert stats.last_error.message == "sensor unplugged" and stats.last_error.iteration == 2
    host.stop()


def test_resume_false_ends_that_loop_only():
    host = SteppedHost(Failing)
    toasts = []
    host.toasts.subscribe(toasts.append)
    host.start()
    host.advance(1000)
    stats = host.stats()
    assert stats["Fragile"].state is LoopState.ENDED and stats["Fragile"].ticks == 2
    assert host.ended_loops == ["Fragile"]
    assert stats["Flaky"].ticks > 5
    assert "Ladder broken: 'gone'" in toasts
    assert any(t.startswith("Ladder ended: loop Fragile") for t in toasts)
    host.stop()
    assert host.stats()["Fragile"].state is LoopState.ENDED
    assert host.stats()["Flaky"].state is LoopState.STOPPED


def test_max_restarts_then_the_loop_ends():
    class Cart(CartDefinition):
        @use_ladder_logic(interval_ms=10, resume_retry_delay=10, max_restarts=3)
        class Always(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                raise RuntimeError("always")

    host = SteppedHost(Cart)
    host.start()
    host.advance(1000)
    stats = host.stats()["Always"]
    assert stats.restarts == 3 and stats.ticks == 4 and stats.state is LoopState.ENDED
    host.stop()


def test_repeated_identical_toasts_fold_with_a_count():
    class Cart(CartDefinition):
        @use_ladder_logic(interval_ms=10, resume_retry_delay=1000)
        class EverySecond(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                raise RuntimeError("stuck")

    host = SteppedHost(Cart)
    delivered = []
    host.toasts.subscribe(delivered.append)
    host.start()
    host.advance(60_000)  # 61 failures, one per second
    assert host.stats()["EverySecond"].errors == 61
    assert 3 <= len(delivered) <= 10, [t.describe() for t in delivered]
    assert delivered[-1].count > 50
    recent = host.toasts.recent()
    assert len(recent) == 1 and recent[0].count == 61 and recent[0] == "Ladder broken: stuck"
    host.stop()


def test_init_failure_chains_calls_shutdown_and_starts_no_loop():
    class Cart(CartDefinition):
        shutdowns = 0

        def init(self) -> None:
            raise ConnectionError("CAN interface can0 not found")

        def shutdown(self) -> None:
            type(self).shutdowns += 1

        @use_ladder_logic(interval_ms=10)
        class Loop(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                raise AssertionError("must not run")

    host = SteppedHost(Cart)
    with pytest.raises(CartInitError, match="can0 not found") as caught:
        host.start()
    assert isinstance(caught.value.__cause__, ConnectionError)
    assert Cart.shutdowns == 1
    assert host.stats()["Loop"].ticks == 0 and host.stats()["Loop"].state is LoopState.IDLE
    host.stop()
    assert Cart.shutdowns == 1


def test_config_reaches_init_and_shutdown_is_called_once():
    class Cart(CartDefinition):
        def init(self) -> None:
            self.radius = self.config["wheel_radius_m"]
            self.shutdowns = 0

        def shutdown(self) -> None:
            self.shutdowns += 1

    with SteppedHost(Cart, config={"wheel_radius_m": 0.1}) as host:
        assert host.cart.radius == 0.1
        with pytest.raises(TypeError):
            host.cart.config["wheel_radius_m"] = 2  # read-only
    host.stop()
    assert host.cart.shutdowns == 1
