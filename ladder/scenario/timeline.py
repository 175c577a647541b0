"""The timeline of a run: every value, toast, step and fault on one time axis.

Times are seconds since the loops started (``origin``, a ``time.monotonic()`` reading; the clock
is system-wide on Linux, so samples a simulator's process takes compare with the cart's).

- ``series``: name -> samples ``(t, value)`` in time order. A cart field is named as the field
  (``linear_velocity``); a simulated device's value ``SIM:DEVICE.key``
  (``can:left.commanded_velocity``). A value holds from its sample until the next one.
- ``toasts``: every toast delivered, at the time it was posted.
- ``events``: each step as it ran (writes, faults, a fault's end) and what went wrong doing it.
- ``loops``: each loop's statistics at the end of the run (``LoopStats.as_dict()``); during the
  run each loop's ``state``, ``iteration``, ``ticks``, ``restarts`` and ``errors`` are series
  ``loop:NAME.KEY`` (``loop:Control.state``).
- ``after_shutdown``: the devices' values (``SIM:DEVICE.key``) and the fields as the cart's
  ``shutdown()`` left them (``after_shutdown_error`` when they could not be read).

:class:`TimelineSampler` fills it during a run: the cart's fields read off the loop threads (a
read is an attribute read) and the bench's device samples, every ``interval_s``.
:meth:`Timeline.to_dict` is its plain form (JSON), for reports and recordings.
"""

from __future__ import annotations

import bisect
import json
import logging
import re
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

logger = logging.getLogger("ladder.scenario")


@dataclass(frozen=True)
class TimelineToast:
    time: float
    text: str
    level: str
    loop: str | None


@dataclass(frozen=True)
class TimelineEvent:
    """Something a step did (``kind``: "set", "refused", "fault", "fault_end", "error") at ``time``."""

    time: float
    step: int
    kind: str
    text: str
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FaultSpan:
    """A fault from its injection to its end (None: it lasted to the end of the run, or it is
    a single happening such as an EMCY)."""

    step: int
    device: str
    kind: str
    start: float
    end: float | None


class Timeline:
    """What a run recorded; appended to by one sampler thread and the step thread."""

    def __init__(self, origin: float = 0.0, duration_s: float = 0.0) -> None:
        self.origin = origin
        self.duration_s = duration_s
        self.series: dict[str, list[tuple[float, Any]]] = {}
        self._times: dict[str, list[float]] = {}
        self.toasts: list[TimelineToast] = []
        self.events: list[TimelineEvent] = []
        self.step_times: dict[int, float] = {}  # step number -> when the step ran
        self.loops: dict[str, dict[str, Any]] = {}
        self.after_shutdown: dict[str, Any] = {}
        self.after_shutdown_error: str | None = None
        self.lock = threading.Lock()
        #: Called with each event as it is added (a recording of the run takes them so).
        self.event_listeners: list[Callable[[TimelineEvent], None]] = []

    def since_origin(self, monotonic: float) -> float:
        return monotonic - self.origin

    def add_sample(self, name: str, t: float, value: Any) -> None:
        """A value of series ``name`` at ``t``; samples must come in time order per series."""
        with self.lock:
            samples = self.series.get(name)
            if samples is None:
                samples = self.series[name] = []
                self._times[name] = []
            times = self._times[name]
            if times and t < times[-1]:
                return  # late duplicate from another source: keep the series ordered
            samples.append((t, value))
            times.append(t)

    def add_toast(self, t: float, text: str, level: str = "info", loop: str | None = None) -> None:
        with self.lock:
            self.toasts.append(TimelineToast(t, text, level, loop))

    def first_toast(self, pattern: str, start: float, level: str | None = None) -> TimelineToast | None:
        """The first toast matching ``pattern`` (and ``level``) at or after ``start``."""
        compiled = re.compile(pattern)
        with self.lock:
            return next((toast for toast in self.toasts if toast.time >= start and compiled.search(toast.text)
                         and (level is None or toast.level == level)), None)

    def add_event(self, event: TimelineEvent) -> None:
        with self.lock:
            self.events.append(event)
        for listener in list(self.event_listeners):
            listener(event)

    def samples(self, name: str, start: float, end: float) -> list[tuple[float, Any]]:
        """The samples of ``name`` in force from ``start`` to ``end``: the one holding at
        ``start`` (stamped ``start``), then every sample up to ``end``."""
        with self.lock:
            samples = self.series.get(name, [])
            times = self._times.get(name, [])
            first = bisect.bisect_right(times, start)
            last = bisect.bisect_right(times, end)
            window = list(samples[first:last])
            if first > 0:
                window.insert(0, (start, samples[first - 1][1]))
        return window

    def value_at(self, name: str, t: float) -> tuple[float, Any] | None:
        """The sample of ``name`` holding at ``t`` (its own time and value), or None."""
        with self.lock:
            times = self._times.get(name, [])
            index = bisect.bisect_right(times, t) - 1
            return self.series[name][index] if index >= 0 else None

    def toasts_between(self, start: float, end: float) -> list[TimelineToast]:
        with self.lock:
            return [toast for toast in self.toasts if start <= toast.time <= end]

    def fault_spans(self) -> list[FaultSpan]:
        """Each fault with its end: the ``for_s`` end, else the first later fault on the device
        whose kind ends it, else the end of the run (or None for a one-off happening)."""
        with self.lock:
            events = sorted(self.events, key=lambda event: event.time)
        spans: list[FaultSpan] = []
        open_spans: dict[tuple[str, str], int] = {}  # (device, ending kind) -> index in spans
        for event in events:
            if event.kind not in ("fault", "fault_end"):
                continue
            device = event.detail.get("device", "")
            key = (device, event.detail.get("fault", ""))
            if key in open_spans:
                index = open_spans.pop(key)
                spans[index] = FaultSpan(spans[index].step, device, spans[index].kind, spans[index].start, event.time)
            if event.kind == "fault":
                ends = event.detail.get("ends")
                spans.append(FaultSpan(event.step, device, event.detail.get("fault", ""), event.time,
                                       None if ends else event.time))
                if ends:
                    open_spans[(device, ends)] = len(spans) - 1
        return [span if span.end is not None else FaultSpan(span.step, span.device, span.kind, span.start,
                                                            self.duration_s) for span in spans]

    def to_dict(self) -> dict[str, Any]:
        """The timeline as plain data (lists and dicts), times in seconds since ``origin``."""
        with self.lock:
            return {
                "origin_monotonic": self.origin,
                "duration_s": self.duration_s,
                "series": {name: [list(sample) for sample in samples] for name, samples in self.series.items()},
                "toasts": [asdict(toast) for toast in self.toasts],
                "events": [asdict(event) for event in self.events],
                "step_times": {str(number): t for number, t in self.step_times.items()},
                "loops": self.loops,
                "after_shutdown": self.after_shutdown,
                "after_shutdown_error": self.after_shutdown_error,
            }

    def write_json(self, path: str) -> None:
        with open(path, "w", encoding="utf-8") as file:
            json.dump(self.to_dict(), file, default=str)


def plain_value(value: Any) -> Any:
    """A field's value as the timeline keeps it: bool, int, float and str as they are, an enum
    as its value, anything else as its text."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    inner = getattr(value, "value", None)
    if isinstance(inner, (bool, int, float, str)):
        return inner
    return str(value)


class TimelineSampler:
    """Samples the cart's fields and the bench's devices into a timeline every ``interval_s``,
    on a thread of its own."""

    def __init__(
        self,
        timeline: Timeline,
        read_fields: Callable[[], dict[str, Any]],
        take_device_samples: Callable[[], list[tuple[float, dict[str, dict[str, Any]]]]] | None,
        interval_s: float,
    ) -> None:
        self.timeline = timeline
        self.read_fields = read_fields
        self.take_device_samples = take_device_samples
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.errors = 0

    def sample_once(self) -> None:
        now = time.monotonic()
        t = self.timeline.since_origin(now)
        try:
            for name, value in self.read_fields().items():
                self.timeline.add_sample(name, t, plain_value(value))
            if self.take_device_samples is not None:
                for when, devices in self.take_device_samples():
                    device_t = self.timeline.since_origin(when)
                    for device, state in devices.items():
                        for key, value in state.items():
                            self.timeline.add_sample(f"{device}.{key}", device_t, plain_value(value))
        except Exception:  # noqa: BLE001 - a missed sample must not end the sampling
            self.errors += 1
            if self.errors == 1:
                logger.exception("scenario: sampling failed")

    def _run(self) -> None:
        next_at = time.monotonic()
        while True:
            self.sample_once()
            next_at += self.interval_s
            if self._stop.wait(max(0.0, next_at - time.monotonic())):
                return
            if next_at < time.monotonic() - self.interval_s:
                next_at = time.monotonic()  # descheduled for a while: no burst of samples

    def start(self) -> TimelineSampler:
        self._thread = threading.Thread(target=self._run, name="scenario-sampler", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop sampling after one last sample (the state at the end of the run)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        self.sample_once()
