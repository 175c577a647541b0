"""The check the driver tests use to prove a tick never waits on the link can fail."""

from __future__ import annotations

import pytest

from drivers.testing import check_ticks_never_wait

CHEAP = 0.0002  # a tick that hands a command over: a fraction of a millisecond


@pytest.mark.timeout(10)
def test_a_tick_that_waited_out_a_link_timeout_fails_it() -> None:
    with pytest.raises(AssertionError, match="longest tick 100.00 ms"):
        check_ticks_never_wait([CHEAP] * 200 + [0.100])


@pytest.mark.timeout(10)
def test_ticks_doing_bus_transactions_fail_it() -> None:
    with pytest.raises(AssertionError, match="typical tick 3.00 ms"):
        check_ticks_never_wait([0.003] * 50)  # an RTU transaction in every tick


@pytest.mark.timeout(10)
def test_many_long_ticks_fail_it_one_descheduled_tick_does_not() -> None:
    with pytest.raises(AssertionError, match="3 of 53 ticks took 40 ms or more"):
        check_ticks_never_wait([CHEAP] * 50 + [0.045] * 3)
    check_ticks_never_wait([CHEAP] * 200 + [0.060])  # the machine took the thread away once
    with pytest.raises(AssertionError, match="no ticks ran"):
        check_ticks_never_wait([])
