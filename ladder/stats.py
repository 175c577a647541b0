"""Per-loop statistics, cheap enough to keep on always and readable from any thread.

Lateness (tick start minus due time) and operation duration are kept two ways: a cumulative
histogram over fixed bounds (for dashboards and Prometheus), and a window of the most recent
samples from which percentiles are computed when someone reads them.
"""

from __future__ import annotations

import bisect
import enum
import math
import threading
import time
from array import array
from dataclasses import dataclass, field
from typing import Any

# Upper bounds in seconds of the histogram buckets; a last bucket takes everything above.
HISTOGRAM_BOUNDS_S: tuple[float, ...] = (
    0.00005, 0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25,
    0.5, 1.0, 2.5, 5.0, 10.0,
)
WINDOW = 2048


class LoopState(enum.Enum):
    IDLE = "idle"  # declared, not started
    RUNNING = "running"
    RESTARTING = "restarting"  # waiting resume_retry_delay after an exception
    STOPPED = "stopped"  # stopped by the host
    ENDED = "ended"  # ended by an exception (resume=False, or max_restarts used up)


@dataclass(frozen=True)
class Distribution:
    """Percentiles over the recent window, and all-time max and histogram, in milliseconds."""

    count: int
    p50_ms: float
    p95_ms: float
    p99_ms: float
    max_ms: float
    mean_ms: float
    sum_s: float
    histogram: tuple[int, ...]  # counts per bucket; bounds in HISTOGRAM_BOUNDS_S, last = above

    def as_dict(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "p50_ms": self.p50_ms,
            "p95_ms": self.p95_ms,
            "p99_ms": self.p99_ms,
            "max_ms": self.max_ms,
            "mean_ms": self.mean_ms,
            "sum_s": self.sum_s,
            "histogram": list(self.histogram),
        }


class _Recorder:
    """Samples in seconds: recent window, running max/sum, histogram."""

    __slots__ = ("window", "position", "count", "maximum", "total", "buckets")

    def __init__(self) -> None:
        self.window = array("d", bytes(8 * WINDOW))
        self.position = 0
        self.count = 0
        self.maximum = 0.0
        self.total = 0.0
        self.buckets = [0] * (len(HISTOGRAM_BOUNDS_S) + 1)

    def add(self, seconds: float) -> None:
        self.window[self.position] = seconds
        self.position = (self.position + 1) % WINDOW
        self.count += 1
        self.total += seconds
        if seconds > self.maximum:
            self.maximum = seconds
        self.buckets[bisect.bisect_left(HISTOGRAM_BOUNDS_S, seconds)] += 1

    def copy(self) -> _Recorder:
        """A copy taken quickly (under the writer's lock); sort and summarise it afterwards."""
        copied = _Recorder.__new__(_Recorder)
        copied.window = self.window[: min(self.count, WINDOW)]
        copied.position = self.position
        copied.count = self.count
        copied.maximum = self.maximum
        copied.total = self.total
        copied.buckets = list(self.buckets)
        return copied

    def distribution(self) -> Distribution:
        recent = sorted(self.window[: min(self.count, WINDOW)])

        def percentile(fraction: float) -> float:
            if not recent:
                return 0.0
            index = min(len(recent) - 1, max(0, math.ceil(fraction * len(recent)) - 1))
            return recent[index] * 1000.0

        return Distribution(
            count=self.count,
            p50_ms=percentile(0.50),
            p95_ms=percentile(0.95),
            p99_ms=percentile(0.99),
            max_ms=self.maximum * 1000.0,
            mean_ms=(self.total / self.count * 1000.0) if self.count else 0.0,
            sum_s=self.total,
            histogram=tuple(self.buckets),
        )


@dataclass(frozen=True)
class LoopError:
    """The last exception a loop caught."""

    message: str
    type_name: str
    time: float  # time.time() when caught
    iteration: int


@dataclass(frozen=True)
class LoopStats:
    """A snapshot of one loop's statistics."""

    name: str
    interval_ms: float
    state: LoopState
    ticks: int  # operation() calls since the host started, over all restarts
    #: Seconds from the first tick's due time to the last tick's start: the window ``ticks`` were
    #: counted in (on the loop's own clock, so it holds however late the host's start or stop).
    running_s: float
    iteration: int  # the iteration the next tick will get
    tick_rate_hz: float  # measured over the last few seconds
    lateness: Distribution
    duration: Distribution
    overruns: int  # ticks that finished after the next tick's due time
    skipped: int  # ticks dropped by the overrun policy
    restarts: int
    errors: int
    stalls: int
    last_error: LoopError | None
    realtime: str  # "off", "SCHED_FIFO priority N", or why it was refused
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "interval_ms": self.interval_ms,
            "state": self.state.value,
            "ticks": self.ticks,
            "running_s": self.running_s,
            "iteration": self.iteration,
            "tick_rate_hz": self.tick_rate_hz,
            "lateness": self.lateness.as_dict(),
            "duration": self.duration.as_dict(),
            "overruns": self.overruns,
            "skipped": self.skipped,
            "restarts": self.restarts,
            "errors": self.errors,
            "stalls": self.stalls,
            "last_error": None
            if self.last_error is None
            else {
                "message": self.last_error.message,
                "type": self.last_error.type_name,
                "time": self.last_error.time,
                "iteration": self.last_error.iteration,
            },
            "realtime": self.realtime,
        }


class StatsRecorder:
    """Written by one loop's thread, read by anyone through :meth:`snapshot`."""

    def __init__(self, name: str, interval_ms: float) -> None:
        self.name = name
        self.interval_ms = interval_ms
        self.lock = threading.Lock()
        self.lateness = _Recorder()
        self.duration = _Recorder()
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0
        self.restarts = 0
        self.errors = 0
        self.stalls = 0
        self.last_error: LoopError | None = None
        self.realtime = "off"
        self._first_due: float | None = None
        self._last_started = 0.0
        self.rate_window_s = max(2.0, 3 * interval_ms / 1000.0)
        # tick-rate measurement: ticks and time at the start of the current window, and the
        # rate measured over the previous window
        self._rate_mark_time: float | None = None
        self._rate_mark_ticks = 0
        self._rate = 0.0

    def record_tick(self, lateness_s: float, duration_s: float, now: float) -> None:
        started = now - duration_s
        with self.lock:
            self.ticks += 1
            self._last_started = started
            if self._first_due is None:
                self._first_due = started - lateness_s
            self.lateness.add(lateness_s if lateness_s > 0.0 else 0.0)
            self.duration.add(duration_s)
            mark = self._rate_mark_time
            if mark is None:
                self._rate_mark_time = now
                self._rate_mark_ticks = self.ticks
            elif now - mark >= self.rate_window_s:
                self._rate = (self.ticks - self._rate_mark_ticks) / (now - mark)
                self._rate_mark_time = now
                self._rate_mark_ticks = self.ticks

    def record_error(self, error: BaseException, iteration: int) -> None:
        message = str(error) or type(error).__name__
        with self.lock:
            self.errors += 1
            self.last_error = LoopError(message, type(error).__name__, time.time(), iteration)

    def snapshot(self, state: LoopState, iteration: int, now: float) -> LoopStats:
        with self.lock:
            rate = self._rate
            mark = self._rate_mark_time
            if mark is not None and now - mark >= self.rate_window_s * 2:
                rate = 0.0  # no tick for a while: the last measured rate is stale
            elif mark is not None and rate == 0.0 and now > mark:
                rate = (self.ticks - self._rate_mark_ticks) / (now - mark)  # first window
            lateness = self.lateness.copy()
            duration = self.duration.copy()
            counters = (self.ticks, self.overruns, self.skipped, self.restarts, self.errors,
                        self.stalls, self.last_error, self.realtime)
            running_s = 0.0 if self._first_due is None else self._last_started - self._first_due
        # sorting the windows happens outside the lock the loop thread takes after each tick
        ticks, overruns, skipped, restarts, errors, stalls, last_error, realtime = counters
        return LoopStats(
            name=self.name,
            interval_ms=self.interval_ms,
            state=state,
            ticks=ticks,
            running_s=running_s,
            iteration=iteration,
            tick_rate_hz=rate,
            lateness=lateness.distribution(),
            duration=duration.distribution(),
            overruns=overruns,
            skipped=skipped,
            restarts=restarts,
            errors=errors,
            stalls=stalls,
            last_error=last_error,
            realtime=realtime,
        )
