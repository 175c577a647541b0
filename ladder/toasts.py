"""Toasts: the seed's Hedingben, a small publish/subscribe channel for short messages to people.

Any part of a host posts; subscribers (a console, the dashboard, a test) are called off the loop
threads. Recent toasts are kept. A toast repeated with the same text from the same loop is
delivered the first few times, then folded: it is counted, and delivered again with its count at
most once per fold interval, so a loop failing every second stays visible without flooding.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Callable

logger = logging.getLogger("ladder.toasts")

Subscriber = Callable[["Toast"], object]

DISPATCHER_IDLE_S = 30.0  # an idle delivery thread ends after this; the next toast starts one


class Toast(str):
    """A toast is its text (so it compares and prints as a string) with where it came from."""

    text: str
    loop: str | None
    level: str
    time: float
    count: int

    def __new__(
        cls,
        text: str,
        loop: str | None = None,
        *,
        level: str = "info",
        time: float = 0.0,
        count: int = 1,
    ) -> Toast:
        toast = super().__new__(cls, text)
        toast.text = text
        toast.loop = loop
        toast.level = level
        toast.time = time
        toast.count = count
        return toast

    def describe(self) -> str:
        """One line for a console: source, text, and the fold count when above one."""
        where = f"[{self.loop}] " if self.loop else ""
        repeats = f" (x{self.count})" if self.count > 1 else ""
        return f"{where}{self.text}{repeats}"

    def __repr__(self) -> str:
        return f"Toast({self.text!r}, loop={self.loop!r}, level={self.level!r}, count={self.count})"


@dataclass
class _FoldRecord:
    toast: Toast
    count: int
    first_time: float
    last_time: float
    delivered_count: int
    delivered_at: float


class Toasts:
    """The channel. ``synchronous=True`` delivers on the posting thread (for the stepped host)."""

    def __init__(
        self,
        *,
        clock: Callable[[], float] = time.monotonic,
        synchronous: bool = False,
        keep: int = 200,
        deliver_first: int = 3,
        fold_interval_s: float = 10.0,
        fold_window_s: float = 60.0,
    ) -> None:
        self._clock = clock
        self._synchronous = synchronous
        self._deliver_first = deliver_first
        self._fold_interval_s = fold_interval_s
        self._fold_window_s = fold_window_s
        self._lock = threading.Lock()
        self._subscribers: list[Subscriber] = []
        self._recent: collections.OrderedDict[tuple[str, str | None], _FoldRecord] = (
            collections.OrderedDict()
        )
        self._keep = keep
        self._posted = 0
        self._queue: queue.SimpleQueue[Toast | None] = queue.SimpleQueue()
        self._dispatcher: threading.Thread | None = None
        self._idle = threading.Condition(self._lock)
        self._undelivered = 0

    def subscribe(self, subscriber: Subscriber) -> Callable[[], None]:
        """Call ``subscriber(toast)`` for each delivered toast; returns a function to unsubscribe."""
        with self._lock:
            self._subscribers.append(subscriber)

        def unsubscribe() -> None:
            with self._lock:
                if subscriber in self._subscribers:
                    self._subscribers.remove(subscriber)

        return unsubscribe

    def post(self, text: str, loop: str | None = None, *, level: str = "info") -> Toast:
        """Post a toast; returns it as recorded (its count says how often it was seen)."""
        now = self._clock()
        key = (text, loop)
        with self._lock:
            self._posted += 1
            record = self._recent.get(key)
            if record is not None and now - record.last_time <= self._fold_window_s:
                record.count += 1
                record.last_time = now
                self._recent.move_to_end(key)
                deliver = (
                    record.count <= self._deliver_first
                    or now - record.delivered_at >= self._fold_interval_s
                )
            else:
                record = _FoldRecord(Toast(text, loop), 1, now, now, 0, now)
                self._recent[key] = record
                while len(self._recent) > self._keep:
                    self._recent.popitem(last=False)
                deliver = True
            toast = Toast(text, loop, level=level, time=time.time(), count=record.count)
            record.toast = toast
            if deliver:
                record.delivered_count = record.count
                record.delivered_at = now
                if not self._synchronous:
                    self._undelivered += 1
        if deliver:
            if self._synchronous:
                self._deliver(toast)
            else:
                self._enqueue(toast)
        return toast

    def recent(self) -> list[Toast]:
        """The kept toasts, oldest first, each with its count of repeats."""
        with self._lock:
            return [record.toast for record in self._recent.values()]

    @property
    def posted(self) -> int:
        """How many toasts were posted, folded ones included."""
        return self._posted

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until every delivered toast has reached the subscribers; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while self._undelivered:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._idle.wait(remaining)
        return True

    def _deliver(self, toast: Toast) -> None:
        with self._lock:
            subscribers = list(self._subscribers)
        for subscriber in subscribers:
            try:
                subscriber(toast)
            except Exception:
                logger.exception("toast subscriber %r failed on %r", subscriber, toast.text)

    def release_dispatcher(self) -> None:
        """Let the delivery thread end once the queue is empty; the next toast starts another.

        A host calls this when it stops, so a process that builds many hosts (a test run) does
        not keep one idle thread per host.
        """
        with self._lock:
            if self._dispatcher is not None:
                self._queue.put(None)

    def _enqueue(self, toast: Toast) -> None:
        # Under the lock, so the dispatcher cannot decide the queue is empty and end between
        # this put and the check that a dispatcher is running.
        with self._lock:
            self._queue.put(toast)
            if self._dispatcher is None:
                self._dispatcher = threading.Thread(
                    target=self._dispatch, name="ladder-toasts", daemon=True
                )
                self._dispatcher.start()

    def _dispatch(self) -> None:
        while True:
            try:
                toast = self._queue.get(timeout=DISPATCHER_IDLE_S)
            except queue.Empty:
                toast = None
            if toast is None:
                with self._lock:
                    if self._queue.empty():
                        self._dispatcher = None
                        return
                continue
            self._deliver(toast)
            with self._lock:
                self._undelivered -= 1
                if not self._undelivered:
                    self._idle.notify_all()
