"""Reading a recording back: its MCAP parts, in order, into a scenario :class:`Timeline` (fields,
devices, toasts, events) with each loop's ticks, so ``ladder plot`` draws it as a scenario run.

Every write of an upper IO field from outside the loops is a ``write`` event of the timeline;
:attr:`RecordingData.writes` lists them (field, value, previous, source), and
:attr:`RecordingData.faults` the bench faults a scenario injected and their ends.

Times are seconds since the loops started (the ``ladder.origin`` metadata; the first message
when the part holding it was removed by rotation). A part that ends early (the process died
before closing it) is read up to where it ends, and said so; a file of another run found under
the same name is left out, and said so.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ladder.errors import LadderError
from ladder.recording.files import existing_parts
from ladder.recording.recorder import (
    LOG_LEVELS,
    MCAP_SUFFIX,
    TOPIC_DEVICES,
    TOPIC_DIAGNOSTICS,
    TOPIC_EVENTS,
    TOPIC_FIELDS,
    TOPIC_LOOPS,
    TOPIC_TOASTS,
)
from ladder.scenario.timeline import Timeline, TimelineEvent

logger = logging.getLogger("ladder.recording")

_LEVEL_NAMES = {number: name for name, number in LOG_LEVELS.items()}
#: How many fields gone stale a recording's description lists one by one.
STALE_EVENTS_SHOWN = 10


@dataclass
class LoopTicks:
    """One loop's recorded ticks: when each started (s since the loops started) and its timing."""

    name: str
    interval_ms: float | None = None
    times: list[float] = field(default_factory=list)
    lateness_ms: list[float] = field(default_factory=list)
    duration_ms: list[float] = field(default_factory=list)
    overruns: int = 0
    failures: int = 0
    restarts: int = 0

    def statistics(self) -> dict[str, Any]:
        """Ticks, overruns, failures, restarts, and lateness and duration p50 / p99 / max (ms)."""

        def percentile(values: list[float], fraction: float) -> float:
            if not values:
                return 0.0
            ordered = sorted(values)
            return ordered[min(len(ordered) - 1, max(0, math.ceil(fraction * len(ordered)) - 1))]

        return {
            "ticks": len(self.times), "overruns": self.overruns, "failures": self.failures,
            "restarts": self.restarts,
            "lateness_p50_ms": percentile(self.lateness_ms, 0.5),
            "lateness_p99_ms": percentile(self.lateness_ms, 0.99),
            "lateness_max_ms": max(self.lateness_ms, default=0.0),
            "duration_p99_ms": percentile(self.duration_ms, 0.99),
        }


@dataclass(frozen=True)
class RecordedWrite:
    """One write of an upper IO field from outside the loops: when (s since the loops started),
    which field, the value set and the one before, and who wrote it (``dashboard``, ``script``,
    ``scenario``, ``replay``, ...)."""

    time: float
    field: str
    value: Any
    previous: Any
    source: str


@dataclass(frozen=True)
class RecordedFault:
    """A bench fault as a scenario injected it (``kind`` "fault") or ended it ("fault_end"):
    when, the device (``SIM:DEVICE``), the fault's kind, its arguments, and the kind that ends it."""

    time: float
    kind: str
    device: str
    fault: str
    arguments: dict[str, Any]
    ends: str | None = None
    step: int = 0

    @property
    def simulator(self) -> str:
        return self.device.partition(":")[0]


@dataclass
class RecordingData:
    """A recording read back (see the module docstring)."""

    path: Path
    parts: list[Path]
    run: dict[str, str]
    fields: list[dict[str, Any]]
    timeline: Timeline
    loops: dict[str, LoopTicks]
    diagnostics: list[tuple[float, dict[str, Any]]]
    end: dict[str, Any] | None
    problems: list[str]
    origin_ns: int
    duration_s: float

    @property
    def writes(self) -> list[RecordedWrite]:
        """Every recorded write, in time order (see :class:`RecordedWrite`)."""
        writes = []
        for event in self.timeline.events:
            detail = event.detail
            if event.kind == "write" and isinstance(detail.get("field"), str):
                writes.append(RecordedWrite(event.time, detail["field"], detail.get("value"), detail.get("previous"),
                                            str(detail.get("source", ""))))
        return sorted(writes, key=lambda write: write.time)

    @property
    def faults(self) -> list[RecordedFault]:
        """The bench faults injected and ended, in time order (see :class:`RecordedFault`)."""
        faults = []
        for event in self.timeline.events:
            detail = event.detail
            if event.kind in ("fault", "fault_end") and isinstance(detail.get("device"), str) \
                    and isinstance(detail.get("fault"), str):
                faults.append(RecordedFault(event.time, event.kind, detail["device"], detail["fault"],
                                            dict(detail.get("arguments") or {}), detail.get("ends"), event.step))
        return sorted(faults, key=lambda fault: fault.time)

    @property
    def units(self) -> dict[str, str]:
        return {item["name"]: item.get("unit", "") for item in self.fields}

    def describe(self) -> str:
        """A few lines: what was recorded, for how long, and each loop's timing."""
        lines = [f"recording {self.path}: cart {self.run.get('cart', '?')}, {len(self.parts)} part(s), "
                 f"{self.duration_s:.1f} s"]
        for name, ticks in self.loops.items():
            stats = ticks.statistics()
            lines.append(
                f"  loop {name}: {stats['ticks']} ticks, lateness p50 {stats['lateness_p50_ms']:.3f} ms, "
                f"p99 {stats['lateness_p99_ms']:.3f} ms, max {stats['lateness_max_ms']:.3f} ms; "
                f"overruns {stats['overruns']}, failed ticks {stats['failures']}, restarts {stats['restarts']}")
        lines.append(f"  {len(self.timeline.toasts)} toasts, {len(self.timeline.events)} events "
                     f"({len(self.writes)} writes, {len(self.faults)} faults), {len(self.timeline.series)} series")
        stale = [event for event in self.timeline.events if event.kind == "stale"]
        lines += [f"  at {event.time:.3f} s: {event.text}" for event in stale[:STALE_EVENTS_SHOWN]]
        if len(stale) > STALE_EVENTS_SHOWN:
            lines.append(f"  ... and {len(stale) - STALE_EVENTS_SHOWN} more fields gone stale")
        lines += [f"  note: {problem}" for problem in self.problems]
        return "\n".join(lines)


def _mcap_readers() -> tuple[Any, Any]:
    try:
        from mcap import records
        from mcap.stream_reader import StreamReader
    except ImportError:
        raise LadderError("reading a recording needs the mcap package, which is not installed: "
                          "pip install mcap") from None
    return StreamReader, records


@dataclass
class _Part:
    path: Path
    metadata: dict[str, dict[str, str]]
    messages: list[tuple[int, str, bytes]]
    cut_short: str | None


def _read_part(path: Path) -> _Part:
    """Every metadata record and message of one part; up to where it ends, if it ends early."""
    stream_reader, records = _mcap_readers()
    metadata: dict[str, dict[str, str]] = {}
    messages: list[tuple[int, str, bytes]] = []
    channels: dict[int, str] = {}
    cut_short = None
    if not path.is_file():  # a folder, a FIFO (that would never end), a device
        raise LadderError(f"{str(path)!r}: not a regular file, so not a recording")
    try:
        file = open(path, "rb")
    except OSError as error:
        raise LadderError(f"{str(path)!r}: cannot be read: {error.strerror or error}") from None
    with file:
        try:
            for record in stream_reader(file).records:
                if isinstance(record, records.Message):
                    topic = channels.get(record.channel_id)
                    if topic is not None:
                        messages.append((record.log_time, topic, record.data))
                elif isinstance(record, records.Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, records.Metadata):
                    metadata[record.name] = dict(record.metadata)
        except Exception as error:  # noqa: BLE001 - damage: McapError, a bad zstd or lz4 frame, a record
            # claiming 2^40 or 2^63 bytes (MemoryError, OverflowError)... read up to there, and say so
            text = str(error)[:200]
            cut_short = f"{type(error).__name__}: {text}" if text else type(error).__name__
    messages.sort(key=lambda message: message[0])
    return _Part(path, metadata, messages, cut_short)


def recording_parts(path: str | Path) -> list[Path]:
    """The MCAP parts of the recording named ``path``, in the order written."""
    path = Path(path)
    if path.suffix.lower() != MCAP_SUFFIX:
        raise LadderError(f"{str(path)!r}: expected a recording (a file name ending in {MCAP_SUFFIX})")
    parts = existing_parts(path)
    if not parts:
        raise LadderError(f"{str(path)!r}: no such recording (neither the file nor numbered parts of it)")
    return parts


def read_recording(path: str | Path, *, start_s: float | None = None, end_s: float | None = None) -> RecordingData:
    """Read the recording named ``path`` (and its rotated parts); only what lies between
    ``start_s`` and ``end_s`` (seconds since the loops started) when they are given."""
    path = Path(path)
    parts = [_read_part(part) for part in recording_parts(path)]
    problems: list[str] = []
    run_id = parts[-1].metadata.get("ladder.recording", {}).get("run_id")
    kept = []
    for part in parts:
        if part.metadata.get("ladder.recording", {}).get("run_id") != run_id:
            problems.append(f"{part.path.name} is of another recording (left out)")
            continue
        if part.cut_short is not None:
            problems.append(f"{part.path.name} ends early (the recording was cut off): {part.cut_short}; "
                            f"read {len(part.messages)} messages")
        kept.append(part)
    if not any(part.messages for part in kept):
        raise LadderError(f"{str(path)!r}: the recording holds no messages"
                          + (f" ({'; '.join(problems)})" if problems else ""))
    metadata: dict[str, dict[str, str]] = {}
    for part in kept:
        metadata.update(part.metadata)
    run = metadata.get("ladder.run", {})
    origin_text = metadata.get("ladder.origin", {}).get("loops_started_ns")
    first_ns = min(message[0] for part in kept for message in part.messages)
    last_ns = max(message[0] for part in kept for message in part.messages)
    origin_ns = int(origin_text) if origin_text else first_ns
    if kept[0].metadata.get("ladder.recording", {}).get("part") not in (None, "1"):
        problems.append(f"the first {int(kept[0].metadata['ladder.recording']['part']) - 1} part(s) were "
                        f"removed by rotation (--record-keep): the recording starts "
                        f"{(first_ns - origin_ns) / 1e9:.1f} s into the run")
    fields = json.loads(run["fields"]) if run.get("fields") else []
    loops = {item["name"]: LoopTicks(item["name"], item.get("interval_ms"))
             for item in (json.loads(run["loops"]) if run.get("loops") else [])}
    begin = -math.inf if start_s is None else start_s
    finish = math.inf if end_s is None else end_s
    duration = (last_ns - origin_ns) / 1e9
    timeline = Timeline(origin=0.0, duration_s=min(duration, finish) if end_s is not None else duration)
    diagnostics: list[tuple[float, dict[str, Any]]] = []
    end = None
    if "ladder.end" in metadata:
        end = {key: _maybe_json(value) for key, value in metadata["ladder.end"].items()}
    unreadable = 0
    for log_ns, topic, data in _messages(kept):
        t = (log_ns - origin_ns) / 1e9
        if not begin <= t <= finish:
            continue
        try:
            _add_message(timeline, loops, diagnostics, topic, t, json.loads(data))
        except (ValueError, TypeError, AttributeError, KeyError):  # not JSON, or not of its topic's shape
            unreadable += 1
    if unreadable:
        problems.append(f"{unreadable} message(s) could not be read (not of their topic's shape): left out")
    timeline.loops = {name: ticks.statistics() for name, ticks in loops.items()}
    return RecordingData(path, [part.path for part in kept], run, fields, timeline, loops, diagnostics, end,
                         problems, origin_ns, duration)


def _add_message(timeline: Timeline, loops: dict[str, LoopTicks], diagnostics: list[tuple[float, dict[str, Any]]],
                 topic: str, t: float, message: Any) -> None:
    """One recorded message into the timeline; raises TypeError / AttributeError for a wrong shape."""
    if not isinstance(message, dict):
        raise TypeError(f"a {topic} message is a {type(message).__name__}")
    if topic.startswith(TOPIC_LOOPS):
        _add_tick(loops, timeline, topic[len(TOPIC_LOOPS):], t, message)
    elif topic == TOPIC_FIELDS:
        for name, value in message.items():
            timeline.add_sample(name, t, value)
    elif topic == TOPIC_DEVICES:
        for device, state in (message.get("devices") or {}).items():
            for key, value in state.items():
                timeline.add_sample(f"{device}.{key}", t, value)
    elif topic == TOPIC_TOASTS:
        timeline.add_toast(t, message.get("message", ""), _LEVEL_NAMES.get(message.get("level"), "info"),
                           message.get("loop"))
    elif topic == TOPIC_EVENTS:
        timeline.add_event(TimelineEvent(t, message.get("step") or 0, message.get("kind", ""),
                                         message.get("text", ""), message.get("detail") or {}))
    elif topic == TOPIC_DIAGNOSTICS:
        diagnostics.append((t, message.get("devices") or {}))


def _messages(parts: list[_Part]) -> Iterator[tuple[int, str, bytes]]:
    for part in parts:
        yield from part.messages


def _add_tick(loops: dict[str, LoopTicks], timeline: Timeline, name: str, t: float, message: dict[str, Any]) -> None:
    ticks = loops.get(name)
    if ticks is None:
        ticks = loops[name] = LoopTicks(name)
    lateness = float(message.get("lateness_ms", 0.0))
    duration = float(message.get("duration_ms", 0.0))
    ticks.times.append(t)
    ticks.lateness_ms.append(lateness)
    ticks.duration_ms.append(duration)
    ticks.overruns += bool(message.get("overrun"))
    ticks.failures += bool(message.get("failed"))
    if message.get("iteration") == 0 and len(ticks.times) > 1:
        ticks.restarts += 1
    timeline.add_sample(f"loop:{name}.lateness_ms", t, lateness)
    timeline.add_sample(f"loop:{name}.duration_ms", t, duration)


def _maybe_json(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text
