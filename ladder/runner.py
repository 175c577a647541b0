"""One loop's tick logic, shared by the threaded host and the stepped host.

Time is in integer nanoseconds on the host's clock, so a tick grid never drifts and a stepped
clock hits due times exactly. Tick k after a (re)start at ``origin`` is due at
``origin + k * interval``. After each tick the overrun policy picks the next tick: "queue" runs
every missed tick back to back, "skip" drops them all, N keeps at most the N most recent.
"""

from __future__ import annotations

import logging
import os
import sys
import traceback
from typing import TYPE_CHECKING, Any, Callable

from ladder.logic import LadderLogic
from ladder.parameters import LoopParameters
from ladder.stats import LoopState, LoopStats, StatsRecorder

if TYPE_CHECKING:
    from ladder.toasts import Toasts

logger = logging.getLogger("ladder.loop")

NANOSECONDS_PER_MS = 1_000_000


def error_message(error: BaseException) -> str:
    """The text of an exception for a toast: its message, or its type when it has none."""
    return str(error) or type(error).__name__


class LoopRunner:
    """The state of one declared loop on a host: its schedule, its logic object, its statistics."""

    def __init__(
        self,
        loop_class: type[LadderLogic[Any]],
        parameters: LoopParameters,
        cart_name: str,
        toasts: Toasts,
        clock_ns: Callable[[], int],
    ) -> None:
        self.loop_class = loop_class
        self.parameters = parameters
        self.name = loop_class.__name__
        self.cart_name = cart_name
        self.toasts = toasts
        self.clock_ns = clock_ns
        self.interval_ns = max(1, round(parameters.interval_ms * NANOSECONDS_PER_MS))
        self.catch_up_limit = parameters.catch_up_limit
        self.stats = StatsRecorder(self.name, parameters.interval_ms)
        self.state = LoopState.IDLE
        self.logic: LadderLogic[Any] | None = None
        self.origin_ns = 0
        self.index = 0  # grid index of the next tick since the last (re)start
        self.iteration = 0
        self.restart_at_ns = 0
        self.tick_started_ns: int | None = None  # set while operation() runs, for the watchdog
        self.tick_serial = 0
        self.stall_reported_serial = -1
        self.thread_ident: int | None = None
        self.ended_reason: str | None = None

    # --- set-up -------------------------------------------------------------------------------

    def bind(self, cart: Any) -> LadderLogic[Any]:
        """Create the loop object for ``cart`` (the seed's injection of ``self``)."""
        logic = self.loop_class.__new__(self.loop_class)
        logic._ladder_bind(cart, self)
        logic.__init__()
        self.logic = logic
        return logic

    def begin(self, now_ns: int) -> None:
        self.origin_ns = now_ns
        self.index = 0
        self.iteration = 0
        self.state = LoopState.RUNNING

    # --- scheduling ---------------------------------------------------------------------------

    def next_event_ns(self) -> int | None:
        """When this loop next needs the host: its next tick, its restart, or None (finished)."""
        if self.state is LoopState.RUNNING:
            return self.origin_ns + self.index * self.interval_ns
        if self.state is LoopState.RESTARTING:
            return self.restart_at_ns
        return None

    def restart(self, now_ns: int) -> None:
        """Start again after an exception: iteration 0, a new tick grid from now."""
        self.stats.restarts += 1
        logger.info("loop %s of cart %s restarts (restart %d)", self.name, self.cart_name, self.stats.restarts)
        self.begin(now_ns)

    def run_tick(self, due_ns: int, started_ns: int) -> None:
        """Run one tick that was due at ``due_ns`` and starts now, at ``started_ns``."""
        logic = self.logic
        assert logic is not None
        iteration = self.iteration
        logic._ladder_now_ms = started_ns / NANOSECONDS_PER_MS
        if iteration == 0:
            logic._ladder_reset_helpers()
        self.tick_serial += 1
        self.tick_started_ns = started_ns
        failure: Exception | None = None
        try:
            logic.priority_actions.run_pending()
            logic.operation(iteration)
        except Exception as error:
            failure = error
        finished_ns = self.clock_ns()
        self.tick_started_ns = None
        self.iteration = iteration + 1
        self.stats.record_tick(
            (started_ns - due_ns) / 1e9, (finished_ns - started_ns) / 1e9, finished_ns / 1e9
        )
        if failure is not None:
            self._fail(failure, iteration, finished_ns, due_ns)
        else:
            self._schedule_next(finished_ns)

    def _schedule_next(self, finished_ns: int) -> None:
        self.index += 1
        next_due = self.origin_ns + self.index * self.interval_ns
        if finished_ns <= next_due:
            return
        self.stats.overruns += 1
        missed = (finished_ns - self.origin_ns) // self.interval_ns - self.index + 1
        if missed > self.catch_up_limit:
            dropped = int(missed - self.catch_up_limit)
            self.index += dropped
            self.stats.skipped += dropped

    def _fail(self, error: Exception, iteration: int, caught_ns: int, due_ns: int) -> None:
        message = error_message(error)
        self.stats.record_error(error, iteration)
        logger.error(
            "Ladder broken: %s (cart %s, loop %s, iteration %d)",
            message, self.cart_name, self.name, iteration, exc_info=error,
        )
        self.toasts.post(f"Ladder broken: {message}", self.name, level="error")
        parameters = self.parameters
        if not parameters.resume:
            self._end(f"resume=False after: {message}")
            return
        if parameters.max_restarts is not None and self.stats.restarts >= parameters.max_restarts:
            self._end(f"max_restarts={parameters.max_restarts} used up; last error: {message}")
            return
        delay_ns = round(parameters.resume_retry_delay * NANOSECONDS_PER_MS)
        # An operation may take no time on a stepped clock: never restart at the failed tick's own
        # due time, or a loop failing on every tick would never let fake time move on.
        self.restart_at_ns = max(caught_ns + delay_ns, due_ns + 1)
        self.state = LoopState.RESTARTING

    def _end(self, reason: str) -> None:
        self.state = LoopState.ENDED
        self.ended_reason = reason
        logger.error("loop %s of cart %s ended: %s", self.name, self.cart_name, reason)
        self.toasts.post(f"Ladder ended: loop {self.name} ({reason})", self.name, level="error")

    def stop(self) -> None:
        if self.state is not LoopState.ENDED:
            self.state = LoopState.STOPPED

    # --- reports from other threads -----------------------------------------------------------

    def report_fork_failure(self, error: Exception) -> None:
        message = error_message(error)
        logger.error(
            "Ladder fork broken: %s (cart %s, loop %s)", message, self.cart_name, self.name,
            exc_info=error,
        )
        self.toasts.post(f"Ladder fork broken: {message}", self.name, level="error")

    def check_stall(self, now_ns: int) -> bool:
        """Report an operation() running longer than timeout_interval, once per stall."""
        timeout = self.parameters.timeout_interval
        started = self.tick_started_ns
        if timeout is None or started is None:
            return False
        serial = self.tick_serial
        running_ms = (now_ns - started) / NANOSECONDS_PER_MS
        if running_ms <= timeout or self.stall_reported_serial == serial:
            return False
        self.stall_reported_serial = serial
        self.stats.stalls += 1
        where = ""
        frame = sys._current_frames().get(self.thread_ident) if self.thread_ident else None
        if frame is not None:
            where = "".join(traceback.format_stack(frame, limit=6))
        logger.warning(
            "Ladder stalled: loop %s of cart %s has been in operation() for %.0f ms "
            "(timeout_interval %s ms), at:\n%s",
            self.name, self.cart_name, running_ms, timeout, where,
        )
        self.toasts.post(
            f"Ladder stalled: operation() running for {running_ms:.0f} ms "
            f"(timeout_interval {timeout:g} ms)",
            self.name,
            level="warning",
        )
        return True

    def apply_realtime(self) -> None:
        """Ask for SCHED_FIFO for the calling thread when the loop wants it; say so if refused."""
        priority = self.parameters.realtime_priority
        if priority is None:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as error:
            reason = getattr(error, "strerror", None) or str(error)
            self.stats.realtime = f"refused: {reason}"
            logger.warning(
                "loop %s of cart %s asked for realtime scheduling (SCHED_FIFO priority %d) and "
                "the OS refused: %s; it runs on with normal scheduling",
                self.name, self.cart_name, priority, reason,
            )
            self.toasts.post(
                f"realtime scheduling refused ({reason}); running with normal scheduling",
                self.name,
                level="warning",
            )
        else:
            self.stats.realtime = f"SCHED_FIFO priority {priority}"
            logger.info("loop %s of cart %s runs with SCHED_FIFO priority %d", self.name, self.cart_name, priority)

    def snapshot(self) -> LoopStats:
        return self.stats.snapshot(self.state, self.iteration, self.clock_ns() / 1e9)


