"""One loop's tick logic, shared by the threaded host and the stepped host.

Time is in integer nanoseconds on the host's clock, so a tick grid never drifts and a stepped
clock hits due times exactly. Tick k after a start at ``origin`` is due at
``origin + phase + k * interval`` (the threaded host gives each loop a phase, see
:func:`loop_phases_ns`; the stepped host none, so its ticks fall on the exact grid with ties
in declaration order); after a restart at ``t``, at ``t + k * interval``. After each tick the overrun policy picks the next tick: "queue" runs
every missed tick back to back, "skip" drops them all, N keeps at most the N most recent.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import traceback
from typing import TYPE_CHECKING, Any, Callable

from ladder.offload import ProcessWorker
from ladder.logic import LadderLogic
from ladder.parameters import LoopParameters
from ladder.stats import LoopState, LoopStats, StatsRecorder
from ladder.toasts import RepeatFolder

if TYPE_CHECKING:
    from ladder.toasts import Toasts

logger = logging.getLogger("ladder.loop")

NANOSECONDS_PER_MS = 1_000_000


def error_message(error: BaseException) -> str:
    """The text of an exception for a toast: its message, or its type when it has none.

    An exception that is not an ``Exception`` (``SystemExit``, ``KeyboardInterrupt``) is named
    with its type, since its text alone (an exit code) says nothing.
    """
    if not isinstance(error, Exception):
        return f"{type(error).__name__}: {error}" if str(error) else type(error).__name__
    return str(error) or type(error).__name__


def error_kind(error: BaseException) -> tuple[str, str]:
    """What repeats of an error share: its type, and the file and line where it was raised."""
    where = "unknown place"
    frames = traceback.extract_tb(error.__traceback__) if error.__traceback__ is not None else []
    if frames:
        where = f"{frames[-1].filename}:{frames[-1].lineno}"
    return type(error).__qualname__, where


def thread_stack(thread_ident: int | None, limit: int = 8) -> str:
    """Where a running thread is, innermost call last, or a note that it cannot be seen."""
    frame = sys._current_frames().get(thread_ident) if thread_ident is not None else None
    if frame is None:
        return "  (stack not available)\n"
    return "".join(traceback.format_stack(frame, limit=limit))


def _log_repeats(text: str, arguments: tuple[Any, ...], kind: tuple[str, str], times: int, seconds: float) -> None:
    """One line for the repeats of an error whose traceback was logged already."""
    logger.error(
        text + "; the same error (%s raised at %s) %d more times in the last %.0f s (tracebacks folded)",
        *arguments, *kind, times, seconds,
    )


class InjectedLoopFault(Exception):
    """What a loop's tick raises in place of ``operation()`` while a fault is injected
    (:meth:`ladder.host.HostCore.inject_loop_fault`)."""


def loop_phases_ns(intervals_ns: list[int]) -> list[int]:
    """Each loop's phase: where in the fastest loop's interval its ticks fall.

    Loops whose ticks were due at one instant would wake together and wait for each other's
    turn with the interpreter, so the slower loops' work lands on the fastest loop's wake-up
    (measured on the reference cart: its Control ticks shared with the 5 Hz and 1 Hz loops' were
    its latest). The fastest loop (the first declared among equals) keeps phase 0; the others, in
    order of interval and then of declaration, are spread evenly across the fastest interval.
    """
    if not intervals_ns:
        return []
    fastest = min(intervals_ns)
    order = sorted(range(len(intervals_ns)), key=lambda index: (intervals_ns[index], index))
    phases = [0] * len(intervals_ns)
    for rank, index in enumerate(order):
        phases[index] = fastest * rank // len(intervals_ns)
    return phases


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
        #: The host's worker process for ``process_fork`` (set by the host; None: none).
        self.process_worker: ProcessWorker | None = None
        #: A recording's buffer of this loop's ticks (``collections.deque`` with a ``maxlen``), or
        #: None. Each tick appends ``(tick_serial, iteration, due_ns, started_ns, finished_ns,
        #: failed)``: one append, which a deque does atomically, so the recorder's thread drains it
        #: without a lock and the loop thread does no I/O for it (``ladder.recording``).
        self.tick_sink: Any = None
        # Tracebacks of a repeating error are logged the first few times, then counted.
        self._log_folder = RepeatFolder()
        self._log_lock = threading.Lock()
        self._restart_logged = True  # whether the failure before the pending restart was logged
        # An injected fault (inject_loop_fault): ticks left to fail, or the clock it fails until.
        self._fault_lock = threading.Lock()
        self._fault_ticks = 0
        self._fault_until_ns: int | None = None
        self._fault_message = ""

    # --- set-up -------------------------------------------------------------------------------

    def bind(self, cart: Any) -> LadderLogic[Any]:
        """Create the loop object for ``cart`` (the seed's injection of ``self``)."""
        logic = self.loop_class.__new__(self.loop_class)
        logic._ladder_bind(cart, self)
        logic.__init__()
        self.logic = logic
        return logic

    def begin(self, now_ns: int, phase_ns: int = 0) -> None:
        """Start the tick grid: the first tick is due at ``now_ns + phase_ns``."""
        self.origin_ns = now_ns + phase_ns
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
        logger.log(
            logging.INFO if self._restart_logged else logging.DEBUG,
            "loop %s of cart %s restarts (restart %d)", self.name, self.cart_name, self.stats.restarts,
        )
        self.begin(now_ns)

    def inject_fault(self, message: str, count: int | None = None, for_ns: int | None = None) -> None:
        """Make the next ``count`` ticks, or every tick for ``for_ns`` from now, raise
        :class:`InjectedLoopFault` (with ``message``) in place of calling ``operation()``."""
        with self._fault_lock:
            self._fault_message = message
            self._fault_ticks = count or 0
            self._fault_until_ns = None if for_ns is None else self.clock_ns() + for_ns

    def _injected_failure(self, started_ns: int) -> InjectedLoopFault | None:
        if not self._fault_ticks and self._fault_until_ns is None:
            return None  # the usual tick: no lock taken (a fault injected now counts from the next)
        with self._fault_lock:
            if self._fault_ticks > 0:
                self._fault_ticks -= 1
                return InjectedLoopFault(self._fault_message)
            if self._fault_until_ns is not None:
                if started_ns < self._fault_until_ns:
                    return InjectedLoopFault(self._fault_message)
                self._fault_until_ns = None
        return None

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
            injected = self._injected_failure(started_ns)
            if injected is not None:
                raise injected
            logic.operation(iteration)
        except Exception as error:
            failure = error
        finished_ns = self.clock_ns()
        self.tick_started_ns = None
        self.iteration = iteration + 1
        self.stats.record_tick(
            (started_ns - due_ns) / 1e9, (finished_ns - started_ns) / 1e9, finished_ns / 1e9
        )
        sink = self.tick_sink
        if sink is not None:
            sink.append((self.tick_serial, iteration, due_ns, started_ns, finished_ns, failure is not None))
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
        kind = error_kind(error)
        self.stats.record_error(error, iteration)
        if isinstance(error, InjectedLoopFault):
            # A test's own fault: said plainly, without a traceback into the runtime.
            logger.warning("Ladder broken: %s (cart %s, loop %s, iteration %d; injected by inject_loop_fault)",
                           message, self.cart_name, self.name, iteration)
            self._restart_logged = True
        else:
            self._restart_logged = self._log_failure(
                "Ladder broken: %s (cart %s, loop %s, iteration %d)",
                (message, self.cart_name, self.name, iteration), error, kind, caught_ns,
            )
        self.toasts.post(f"Ladder broken: {message}", self.name, level="error", kind=("broken", *kind))
        if self.state is LoopState.STOPPED:
            return  # a tick the host gave up waiting for at stop() ended: nothing to restart
        parameters = self.parameters
        if not parameters.resume:
            self._end(f"resume=False after: {message}")
            return
        if parameters.max_restarts is not None and self.stats.restarts >= parameters.max_restarts:
            self._end(f"max_restarts={parameters.max_restarts} used up; last error: {message}")
            return
        delay_ns = round(parameters.resume_retry_delay * NANOSECONDS_PER_MS)
        # Never before the failed tick's next slot on the grid: with a short delay, a loop failing
        # on every tick still runs at its interval (and a stepped clock moves on).
        self.restart_at_ns = max(caught_ns + delay_ns, due_ns + self.interval_ns)
        self.state = LoopState.RESTARTING

    def _log_failure(
        self, text: str, arguments: tuple[Any, ...], error: BaseException, kind: tuple[str, str], now_ns: int
    ) -> bool:
        """Log an error with its traceback the first few times it repeats, then a count at most
        every 10 s (same loop, type and raising place); True when this one was logged."""
        with self._log_lock:
            decision = self._log_folder.note((text, *kind), now_ns / 1e9)
            decision.record.payload = (text, arguments, kind)
        if not decision.show:
            return False
        if decision.record.count <= self._log_folder.show_first:
            logger.error(text, *arguments, exc_info=error)
        else:
            _log_repeats(text, arguments, kind, decision.folded + 1, decision.since_shown_s)
        return True

    def log_folded_errors(self) -> None:
        """Log the count of each error folded since it was last logged (the host stops)."""
        with self._log_lock:
            pending = [
                (record.payload, record.count - record.shown_count, record.last_time - record.shown_at)
                for record in self._log_folder.records()
                if record.count > record.shown_count
            ]
            for record in self._log_folder.records():
                record.shown_count = record.count
        for (text, arguments, kind), folded, seconds in pending:
            _log_repeats(text, arguments, kind, folded, seconds)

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
        kind = error_kind(error)
        self._log_failure(
            "Ladder fork broken: %s (cart %s, loop %s)", (message, self.cart_name, self.name),
            error, kind, self.clock_ns(),
        )
        self.toasts.post(f"Ladder fork broken: {message}", self.name, level="error", kind=("fork", *kind))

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
        where = self.stack(limit=6)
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

    def stack(self, limit: int = 8) -> str:
        """Where the loop's thread is now (for a stall or a stop that waited in vain)."""
        return thread_stack(self.thread_ident, limit)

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


