"""The restart rule every reference cart keeps (``carts.common.ProtectiveStop``), from its terms.

Machine safety (IEC 60204-1 on restarting after a stop, ISO 13849-1's manual reset, ISO 3691-4
for driverless trucks): a protective stop ends only by a deliberate action, once its cause is
gone. Here: a rising edge of ``reset_faults``, or ``enabled`` switched off and on. A reset given
while the cause is still there counts only if the cause goes within the reset window (the time a
fault reset takes to act), never later; a reset level held from before is no action; an edge
from before the stop is none either.
"""

from __future__ import annotations

import pytest

from carts.common import RESET_WINDOW_MS, ProtectiveStop

CAUSE = "drive left offline"
WAITING = f"waiting for reset_faults after: {CAUSE}"
TICK_MS = 20.0

# Each case: ticks of (ms, causes present, enabled, reset_faults) and the verdict after the last.
CASES = {
    "while the cause is there: stopped for it": (
        [(0, [CAUSE], True, False)], CAUSE),
    "cause gone, nobody acted: waiting, however long": (
        [(0, [CAUSE], True, False), (20, [], True, False), (600_000, [], True, False)], WAITING),
    "cause gone, then a reset edge: driving": (
        [(0, [CAUSE], True, False), (20, [], True, False), (1000, [], True, True)], ""),
    "a reset level held from before the stop is no edge": (
        [(0, [], True, True), (20, [CAUSE], True, True), (40, [], True, True), (10_000, [], True, True)], WAITING),
    "reset while the cause is there, the cause gone within the window: driving": (
        [(0, [CAUSE], True, False), (20, [CAUSE], True, True), (20 + RESET_WINDOW_MS, [], True, True)], ""),
    "reset while the cause is there, the cause gone after the window: waiting": (
        [(0, [CAUSE], True, False), (20, [CAUSE], True, True), (40 + RESET_WINDOW_MS, [], True, True)], WAITING),
    "an edge before the stop does not end it": (
        [(0, [], True, True), (20, [], True, False), (40, [], True, True), (60, [CAUSE], True, True),
         (80, [], True, True)], WAITING),
    "cause gone, enabled off and on: driving": (
        [(0, [CAUSE], True, False), (20, [], True, False), (40, [], False, False), (60, [], True, False)], ""),
    "enabled off during the cause, on after it went: driving": (
        [(0, [CAUSE], True, False), (20, [CAUSE], False, False), (40, [], False, False), (60, [], True, False)], ""),
    "enabled off and on while the cause is there does not end it": (
        [(0, [CAUSE], True, False), (20, [CAUSE], False, False), (40, [CAUSE], True, False), (60, [], True, False)],
        WAITING),
    "disabled says so, whatever the cause": (
        [(0, [CAUSE], False, False)], "disabled"),
    "no cause ever: driving": (
        [(0, [], True, False), (20, [], True, True), (40, [], True, False)], ""),
}


@pytest.mark.timeout(10)
@pytest.mark.parametrize("ticks, verdict", CASES.values(), ids=CASES.keys())
def test_the_restart_rule(ticks, verdict):
    stop = ProtectiveStop()
    for now_ms, causes, enabled, reset in ticks:
        answer = stop.update(causes, enabled, reset, now_ms)
    assert answer == verdict


@pytest.mark.timeout(10)
def test_waiting_for_reset_says_when_only_the_action_is_missing():
    stop = ProtectiveStop()
    assert not stop.waiting_for_reset
    stop.update([CAUSE], True, False, 0)
    assert not stop.waiting_for_reset  # the cause is still there
    stop.update([], True, False, TICK_MS)
    assert stop.waiting_for_reset and stop.latched_by == CAUSE
    stop.update([], True, True, 2 * TICK_MS)
    assert not stop.waiting_for_reset and stop.latched_by is None
