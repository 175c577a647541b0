"""A failing loop never floods: restarts keep to the loop's interval, repeated tracebacks and
toasts fold, and every list of toasts the runtime keeps is bounded."""

from __future__ import annotations

import json
import logging
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from ladder import CartDefinition, LadderLogic, Toasts, use_ladder_logic
from ladder.testing import SteppedHost

REPO = Path(__file__).resolve().parents[2]

FAILING_PLUGIN = textwrap.dedent(
    """
    from ladder import CartDefinition, LadderLogic, use_ladder_logic

    class Cart(CartDefinition):
        @use_ladder_logic(interval_ms=1, resume_retry_delay=0)
        class Failing(LadderLogic["Cart"]):
            def operation(self, iteration):
                self.reads = getattr(self, "reads", 0) + 1
                raise ValueError(f"sensor read {self.reads} out of range")
    """
)

TOASTING_PLUGIN = textwrap.dedent(
    """
    from ladder import CartDefinition, LadderLogic, use_ladder_logic

    class Cart(CartDefinition):
        @use_ladder_logic(interval_ms=1)
        class Chatty(LadderLogic["Cart"]):
            def operation(self, iteration):
                self.cart.toast(f"position {iteration}")
    """
)


def run_plugin(tmp_path: Path, source: str, duration_s: float) -> tuple[subprocess.CompletedProcess[str], dict]:
    plugin = tmp_path / "plugin_cart.py"
    plugin.write_text(source)
    summary = tmp_path / "summary.json"
    config = tmp_path / "cart.toml"
    config.write_text("")  # the cart takes no settings; ladder run needs a config all the same
    result = subprocess.run(
        [sys.executable, "-m", "ladder", "run", f"{plugin}:Cart", "--config", str(config),
         "--duration", str(duration_s), "--summary-json", str(summary)],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    return result, json.loads(summary.read_text()) if summary.exists() else {}


@pytest.mark.timing
@pytest.mark.timeout(60)
def test_a_loop_failing_every_tick_with_no_retry_delay_keeps_its_interval_and_stderr_small(tmp_path: Path):
    duration_s = 4.0
    result, summary = run_plugin(tmp_path, FAILING_PLUGIN, duration_s)
    loop = summary["loops"]["Failing"]
    rate_hz = loop["ticks"] / summary["ran_s"]
    print(f"{loop['ticks']} ticks in {summary['ran_s']:.2f} s ({rate_hz:.0f} Hz), "
          f"{len(result.stderr.encode())} bytes of stderr")
    assert result.returncode == 0, result.stderr[-3000:]
    # a restart waits for the next tick slot: at most one tick per 1 ms interval
    assert loop["ticks"] <= loop["running_s"] * 1000 + 1, loop
    assert loop["errors"] == loop["ticks"] and loop["restarts"] >= loop["ticks"] - 1
    # well under 1 MB for 30 s: the first three tracebacks, then a count every 10 s
    assert len(result.stderr.encode()) < 1_000_000 * duration_s / 30, len(result.stderr)
    assert result.stderr.count("Traceback (most recent call last)") == 3


@pytest.mark.timeout(60)
def test_the_run_command_keeps_a_bounded_list_of_toasts(tmp_path: Path):
    result, summary = run_plugin(tmp_path, TOASTING_PLUGIN, 2.0)
    assert result.returncode == 0, result.stderr[-3000:]
    assert summary["loops"]["Chatty"]["ticks"] > 1000  # many distinct toasts delivered
    print(f"{summary['loops']['Chatty']['ticks']} toasts posted, {len(summary['toasts'])} kept")
    assert 100 <= len(summary["toasts"]) <= 200
    last = summary["loops"]["Chatty"]["ticks"] - 1
    assert summary["toasts"][-1] == f"position {last}"  # the newest are the ones kept


def test_toasts_keep_a_bounded_recent_list():
    toasts = Toasts(synchronous=True, keep=50)
    for number in range(1000):
        toasts.post(f"distinct {number}")
    recent = toasts.recent()
    assert len(recent) == 50 and recent[-1] == "distinct 999"


# --- on the stepped clock: the same rules, exactly ------------------------------------------------


def test_a_restart_with_no_retry_delay_waits_for_the_next_tick_slot():
    class Cart(CartDefinition):
        def init(self) -> None:
            self.times: list[float] = []

        @use_ladder_logic(interval_ms=10, resume_retry_delay=0)
        class Always(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                self.cart.times.append(self.now_ms)
                if len(self.cart.times) > 1000:  # a runaway: end it here instead of hanging
                    self.cart.host.stop()
                raise RuntimeError("always")

    host = SteppedHost(Cart)
    host.start()
    host.cart.host = host
    host.advance(100)
    assert host.cart.times == [10.0 * k for k in range(11)], host.cart.times[:20]
    assert host.stats()["Always"].restarts == 10
    host.stop()


def test_a_restart_after_a_delay_shorter_than_the_interval_keeps_the_interval():
    class Cart(CartDefinition):
        def init(self) -> None:
            self.times: list[float] = []

        @use_ladder_logic(interval_ms=50, resume_retry_delay=20)
        class Sometimes(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                self.cart.times.append(self.now_ms)
                if len(self.cart.times) == 2:
                    raise RuntimeError("once")

    host = SteppedHost(Cart)
    host.start()
    host.advance(200)
    # fails at 50; a 20 ms delay would restart at 70, but the next slot is 100: a new grid there
    assert host.cart.times == [0.0, 50.0, 100.0, 150.0, 200.0]
    host.stop()


def test_a_long_retry_delay_is_kept_and_starts_a_new_grid():
    class Cart(CartDefinition):
        def init(self) -> None:
            self.times: list[float] = []

        @use_ladder_logic(interval_ms=50, resume_retry_delay=120)
        class Sometimes(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                self.cart.times.append(self.now_ms)
                if len(self.cart.times) == 2:
                    raise RuntimeError("once")

    host = SteppedHost(Cart)
    host.start()
    host.advance(300)
    assert host.cart.times == [0.0, 50.0, 170.0, 220.0, 270.0]
    host.stop()


class ChangingErrors(CartDefinition):
    """Two loops failing every second, with a value in the message that changes every time."""

    @use_ladder_logic(interval_ms=10, resume_retry_delay=1000)
    class Sensor(LadderLogic["ChangingErrors"]):
        def operation(self, iteration: int) -> None:
            raise ValueError(f"reading {self.now_ms:.0f} out of range")

    @use_ladder_logic(interval_ms=10, resume_retry_delay=1000)
    class Bus(LadderLogic["ChangingErrors"]):
        def operation(self, iteration: int) -> None:
            if int(self.now_ms) % 2000 == 0:
                raise TimeoutError(f"node 5 silent at {self.now_ms:.0f} ms")
            raise ValueError(f"frame {self.now_ms:.0f} malformed")


def test_error_toasts_fold_by_loop_exception_type_and_place_even_when_the_text_changes():
    host = SteppedHost(ChangingErrors)
    delivered = []
    host.toasts.subscribe(delivered.append)
    host.start()
    host.advance(60_000)  # 61 failures per loop, one a second
    stats = host.stats()
    assert stats["Sensor"].errors == 61 and stats["Bus"].errors == 61
    sensor = [toast for toast in delivered if toast.loop == "Sensor"]
    assert 3 <= len(sensor) <= 10, [toast.describe() for toast in sensor]
    assert sensor[-1].count > 50 and sensor[-1].text.startswith("Ladder broken: reading ")
    recent = {(toast.loop, toast.text.split()[2]): toast for toast in host.toasts.recent()}
    # one record per loop and kind: Sensor's ValueError; Bus's TimeoutError and ValueError apart
    assert sorted(recent) == [("Bus", "frame"), ("Bus", "node"), ("Sensor", "reading")]
    assert recent[("Sensor", "reading")].count == 61
    assert recent[("Sensor", "reading")] == "Ladder broken: reading 60000 out of range"  # the latest text
    assert recent[("Bus", "node")].count + recent[("Bus", "frame")].count == 61
    host.stop()


def test_identical_toasts_from_a_cart_still_fold():
    class Cart(CartDefinition):
        @use_ladder_logic(interval_ms=1000)
        class Watch(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                self.cart.toast("battery not reporting", level="warning")

    host = SteppedHost(Cart)
    delivered = []
    host.toasts.subscribe(delivered.append)
    host.start()
    host.advance(60_000)
    assert 3 <= len(delivered) <= 10 and delivered[-1].count > 50
    host.stop()


def test_tracebacks_of_a_repeating_error_are_folded_like_toasts(caplog):
    class Cart(CartDefinition):
        @use_ladder_logic(interval_ms=10, resume_retry_delay=0)
        class Failing(LadderLogic["Cart"]):
            def operation(self, iteration: int) -> None:
                raise ValueError(f"reading {self.now_ms:.0f} out of range")

    host = SteppedHost(Cart)
    host.start()
    with caplog.at_level(logging.INFO, logger="ladder"):
        host.advance(60_000)  # 6001 failures in 60 s
        host.stop()  # says how often the error came since its last report
    assert host.stats()["Failing"].errors == 6001
    broken = [record for record in caplog.records if "Ladder broken" in record.getMessage()]
    with_traceback = [record for record in broken if record.exc_info]
    assert len(with_traceback) == 3 and all(r.levelno == logging.ERROR for r in broken)
    folded = broken[3:]
    assert 5 <= len(folded) <= 7, [record.getMessage() for record in folded]  # every 10 s, and at stop
    assert "ValueError raised at" in folded[-1].getMessage()
    total_reported = 3 + sum(int(re.search(r"(\d+) more times", record.getMessage())[1]) for record in folded)
    assert total_reported == 6001
    # restarts are logged with the errors that are, not once per tick
    restarts = [record for record in caplog.records if "restarts" in record.getMessage()]
    assert len(restarts) <= 10
