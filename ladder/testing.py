"""Testing loop logic without threads: a host on a fake clock; and scenarios from Python tests.

``SteppedHost`` runs a cart's loops on the caller's thread. ``advance(ms)`` moves the fake clock
on and runs, in due-time order across loops (declaration order on ties), every tick due by the
new time. Intervals, resume delays, iteration resets, toasts and statistics follow the same rules
as in real time; an ``operation()`` takes no fake time, so ticks are never late.

``run_scenario(path, cart=..., seed=...)`` runs a scenario file on the bench in real time and
returns its :class:`~ladder.scenario.ScenarioResult` (``passed``, ``failures``, ``timeline``), for
tests written in Python (see :mod:`ladder.scenario`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ladder.errors import HostStateError
from ladder.host import PROCESS_WORKER_STOP_S, HostCore
from ladder.runner import NANOSECONDS_PER_MS
from ladder.scenario import ScenarioResult, load_scenario, run_scenario
from ladder.stats import LoopState
from ladder.toasts import Toasts


__all__ = ["ScenarioResult", "SteppedHost", "load_scenario", "run_scenario"]


class SteppedHost(HostCore):
    """A host on a fake clock starting at 0 ms.

    ``start()`` builds the cart and calls ``init()``; ``advance(ms)`` runs the ticks due; the
    cart's fields are read and written directly on ``cart``; ``stop()`` calls ``shutdown()``.
    """

    def __init__(self, cart_class: type, config: Mapping[str, Any] | None = None) -> None:
        """A host for ``cart_class`` (its declarations checked now) with ``config`` (a mapping or None)."""
        self._now_ns = 0
        toasts = Toasts(clock=lambda: self._now_ns / 1e9, synchronous=True)
        super().__init__(cart_class, config, toasts, lambda: self._now_ns)

    @property
    def now_ms(self) -> float:
        """The fake clock, in milliseconds since the host was made."""
        return self._now_ns / NANOSECONDS_PER_MS

    def start(self) -> None:
        """Build the cart, call ``init()``, and schedule every loop's first tick at the current time.

        No tick runs until ``advance()``.
        """
        self._claim_start()
        self._build_and_init()
        self._loops_started = True
        for runner in self._runners:
            runner.begin(self._now_ns)

    def advance(self, ms: float) -> int:
        """Move the fake clock ``ms`` on, running every tick due by then; returns how many ran."""
        if ms < 0:
            raise ValueError(f"advance() takes a time >= 0 ms, got {ms!r}")
        if not self._started:
            raise HostStateError("advance() before start()")
        if self._stopped:
            raise HostStateError("advance() after stop()")
        target = self._now_ns + round(ms * NANOSECONDS_PER_MS)
        ran = 0
        while not self._stopped:
            chosen = None
            chosen_time = target + 1
            for runner in self._runners:  # declaration order breaks ties
                event = runner.next_event_ns()
                if event is not None and event < chosen_time:
                    chosen, chosen_time = runner, event
            if chosen is None:
                break
            self._now_ns = max(self._now_ns, chosen_time)
            if chosen.state is LoopState.RESTARTING:
                chosen.restart(chosen_time)
            self.check_stale(self._now_ns)
            chosen.run_tick(chosen_time, self._now_ns)
            ran += 1
        self._now_ns = max(self._now_ns, target)
        return ran

    def stop(self) -> None:
        """Stop the loops and call ``shutdown()`` once. Idempotent."""
        if not self._started:
            return
        if not self._stopped:
            self._stopped = True
            for runner in self._runners:
                runner.stop()
                if runner.logic is not None:
                    for worker in list(runner.logic._ladder_forks.values()):
                        worker.join(10.0)
                runner.log_folded_errors()
        self._call_shutdown()
        self.process_worker.stop(PROCESS_WORKER_STOP_S)

    def __enter__(self) -> SteppedHost:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()
