"""host.inject_loop_fault: a loop's ticks raise in place of operation() (the cart untouched), so
restart behaviour can be tested: on the stepped host to the tick, on the threaded host for real."""

from __future__ import annotations

import threading

import pytest

from ladder import CartDefinition, CartHost, LadderLogic, use_ladder_logic
from ladder.testing import SteppedHost

pytestmark = pytest.mark.timeout(60)


class CountingCart(CartDefinition):
    """A 10 ms loop restarting 100 ms after an exception, recording each operation() call."""

    def init(self) -> None:
        self.calls: list[tuple[float, int]] = []
        self.called = threading.Event()

    @use_ladder_logic(interval_ms=10, resume_retry_delay=100)
    class Loop(LadderLogic["CountingCart"]):
        def operation(self, iteration: int) -> None:
            self.cart.calls.append((self.now_ms, iteration))
            self.cart.called.set()


def test_one_injected_failure_restarts_the_loop_once_after_its_delay():
    host = SteppedHost(CountingCart)
    toasts = []
    host.toasts.subscribe(lambda toast: toasts.append(toast.text))
    host.start()
    host.advance(50)  # ticks at 0..50 ms
    assert host.cart.calls[-1] == (50.0, 5)
    host.inject_loop_fault("Loop", count=1, message="boom on purpose")
    host.advance(300)
    calls = host.cart.calls
    # The tick at 60 ms raised in place of operation(): no call then, none during the 100 ms
    # delay, then iteration 0 again at 160 ms.
    assert (60.0, 6) not in calls
    after = [call for call in calls if call[0] > 50.0]
    assert after[0] == (160.0, 0), after[:3]
    assert after[1] == (170.0, 1)
    stats = host.stats()["Loop"]
    assert stats.restarts == 1 and stats.errors == 1
    assert "Ladder broken: boom on purpose" in toasts
    host.stop()


def test_a_fault_for_a_time_fails_every_tick_until_it_has_passed():
    host = SteppedHost(CountingCart)
    host.start()
    host.advance(0)
    host.inject_loop_fault("Loop", for_s=0.25)
    host.advance(1000)
    stats = host.stats()["Loop"]
    # Failing at 10 ms, retried at 110 and 210 ms (inside the 250 ms): 3 errors; 310 ms runs.
    assert stats.errors == 3 and stats.restarts == 3
    assert [call for call in host.cart.calls if call[0] > 0][0] == (310.0, 0)
    host.stop()


def test_bad_arguments_are_refused_naming_what_was_wrong():
    host = SteppedHost(CountingCart)
    host.start()
    with pytest.raises(ValueError, match=r"has no loop 'Control' \(loops: Loop\)"):
        host.inject_loop_fault("Control", count=1)
    with pytest.raises(ValueError, match="give count or for_s"):
        host.inject_loop_fault("Loop")
    with pytest.raises(ValueError, match="give count or for_s"):
        host.inject_loop_fault("Loop", count=1, for_s=1.0)
    with pytest.raises(ValueError, match="count must be an integer >= 1, got 0"):
        host.inject_loop_fault("Loop", count=0)
    with pytest.raises(ValueError, match="for_s must be a number of seconds > 0, got -1"):
        host.inject_loop_fault("Loop", for_s=-1)
    host.advance(100)
    assert host.stats()["Loop"].errors == 0  # nothing was injected by the refused calls
    host.stop()


def test_the_threaded_host_restarts_after_an_injected_failure():
    host = CartHost(CountingCart)
    host.start()
    try:
        assert host.cart.called.wait(10.0)
        host.inject_loop_fault("Loop", count=1)
        deadline = threading.Event()
        for _ in range(200):
            if host.stats()["Loop"].restarts == 1 and host.cart.calls[-1][1] >= 1:
                break
            deadline.wait(0.05)
        stats = host.stats()["Loop"]
        assert stats.restarts == 1 and stats.errors == 1
        restarted = [index for index, (_, iteration) in enumerate(host.cart.calls) if iteration == 0]
        assert len(restarted) == 2  # the start and the one restart
        before, after = host.cart.calls[restarted[1] - 1], host.cart.calls[restarted[1]]
        # Nothing ran in the resume delay (100 ms); a loaded machine only makes the gap longer.
        assert after[0] - before[0] >= 100.0
    finally:
        host.stop()


def test_an_injected_failure_is_logged_as_a_warning_without_a_traceback(caplog):
    host = SteppedHost(CountingCart)
    host.start()
    host.inject_loop_fault("Loop", count=1, message="planned")
    with caplog.at_level("DEBUG", logger="ladder"):
        host.advance(10)
    (record,) = [r for r in caplog.records if "Ladder broken" in r.getMessage()]
    assert record.levelname == "WARNING" and record.exc_info is None
    assert record.getMessage() == ("Ladder broken: planned (cart CountingCart, loop Loop, iteration 0; "
                                   "injected by inject_loop_fault)")
    host.stop()
