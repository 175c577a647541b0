"""Recording a run: fields, loop ticks, toasts, diagnostics and events to an MCAP file, and what
other recorders (a CAN log) write beside it, all off the loop threads.

The loops hand each tick to a bounded deque (``LoopRunner.tick_sink``: one append per tick, no
I/O, no lock); one recorder thread drains them, samples the cart's fields at ``sample_hz``,
``cart.diagnostics()`` once a second, takes the toasts (subscribed), the events (bench script
steps, scenario steps and faults, every write of an upper IO field from outside the loops) and the simulated
devices' samples, and writes them to the MCAP stream. Its wake-ups sit half a period between the fastest loop's ticks, so it runs while that
loop sleeps.

Topics (JSON messages, JSON schemas; Foxglove plots any number in them):

- ``/ladder/fields``: every IO field of the cart, one message per sample.
- ``/ladder/loops/<Loop>``: one message per tick: ``tick``, ``iteration``, ``lateness_ms``,
  ``duration_ms``, ``overrun``, ``failed``; its log time is when the tick started.
- ``/ladder/toasts``: each toast as a ``foxglove.Log`` (Foxglove's Log panel lists them), with
  ``loop`` and ``count``.
- ``/ladder/diagnostics``: ``cart.diagnostics()`` (device name -> values), once a second, and
  once more when the recording stops after the cart's ``shutdown()`` (how the devices were left).
- ``/ladder/events``: the loops starting and stopping, bench script writes, scenario steps and
  faults (``kind``, ``text``, ``step``, ``detail``). An upper IO field going stale is kind
  ``stale``, its ``detail`` the field, the last value written, its default and
  ``stale_after_ms`` (the next write lifts it). Every write through ``host.write_field``
  (dashboard, bench script, scenario, replay, a program's own) is one event of kind ``write``
  with ``detail`` {``field``, ``value``, ``previous``, ``source``}, at the time the host set it;
  a script's or scenario's ``set`` event beside it is that step's summary, not another write. A
  fault is ``fault`` with {``device`` (``SIM:DEVICE``), ``fault``, ``ends``, ``arguments``} and
  its end ``fault_end`` with {``device``, ``fault``}: what it takes to inject them again.
- ``/ladder/devices``: the simulated devices' states on a bench (``SIM:DEVICE`` -> values).

Log times are nanoseconds since the epoch: the host's monotonic clock plus one offset taken
when the recording starts, so ticks, samples and events keep their order and spacing even if
the wall clock is stepped during the run (a toast keeps the wall-clock time it was posted at).

Other recorders come from installed packages through the ``ladder.recorders`` entry point
group (so ``ladder`` knows nothing of buses): each is called with a :class:`RecorderRequest`
before the cart's ``init()`` and stopped after its ``shutdown()``; ``drivers.canlog`` writes the
frames of every CAN bus the cart opens.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ladder.errors import LadderError
from ladder.fields import FieldKind, fields_of
from ladder.plugins import RECORDER_GROUP, load_registered, registered
from ladder.recording.files import PartFiles, Rotation
from ladder.recording.mcapfile import McapStream, compact_json
from ladder.scenario.timeline import plain_value

logger = logging.getLogger("ladder.recording")

MCAP_SUFFIX = ".mcap"
#: Field samples per second at most when none is chosen (the fastest loop's rate below it).
DEFAULT_MAX_SAMPLE_HZ = 50.0
DIAGNOSTICS_INTERVAL_S = 1.0
DEVICES_INTERVAL_S = 0.1
#: Ticks a loop's buffer holds between two drains (a drain comes every sample period).
TICK_BUFFER = 8192
OTHER_BUFFER = 10_000

TOPIC_FIELDS = "/ladder/fields"
TOPIC_LOOPS = "/ladder/loops/"
TOPIC_TOASTS = "/ladder/toasts"
TOPIC_DIAGNOSTICS = "/ladder/diagnostics"
TOPIC_EVENTS = "/ladder/events"
TOPIC_DEVICES = "/ladder/devices"

#: foxglove.Log levels.
LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}

TICK_SCHEMA = {
    "title": "ladder.LoopTick",
    "description": "one tick of a loop; the message's log time is when it started",
    "type": "object",
    "properties": {
        "tick": {"type": "integer", "description": "ticks run by this loop so far, restarts included"},
        "iteration": {"type": "integer", "description": "operation(iteration): 0 after a start or restart"},
        "lateness_ms": {"type": "number", "description": "start minus due time"},
        "duration_ms": {"type": "number", "description": "how long operation() ran"},
        "overrun": {"type": "boolean", "description": "finished after the next tick's due time"},
        "failed": {"type": "boolean", "description": "operation() raised"},
    },
    "required": ["tick", "iteration", "lateness_ms", "duration_ms", "overrun", "failed"],
}
TOAST_SCHEMA = {
    "title": "foxglove.Log",
    "description": "a toast (a short message to people) as a Foxglove log line",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
        "message": {"type": "string"},
        "name": {"type": "string", "description": "the loop that posted it, or 'cart'"},
        "file": {"type": "string"},
        "line": {"type": "integer"},
        "loop": {"type": ["string", "null"]},
        "count": {"type": "integer", "description": "how often it was posted (repeats fold)"},
    },
}
DIAGNOSTICS_SCHEMA = {
    "title": "ladder.Diagnostics",
    "description": "cart.diagnostics(): each device's health",
    "type": "object",
    "properties": {"devices": {"type": "object", "additionalProperties": {"type": "object"}}},
}
EVENT_SCHEMA = {
    "title": "ladder.Event",
    "description": "the loops starting and stopping, a write of an upper IO field (detail: field, value, "
                   "previous, source), a bench script's or scenario's step, a fault",
    "type": "object",
    "properties": {
        "kind": {"type": "string", "description": "start, stop, write, set, fault, fault_end, error"},
        "text": {"type": "string"},
        "step": {"type": ["integer", "null"]},
        "detail": {"type": "object"},
    },
}
DEVICES_SCHEMA = {
    "title": "ladder.Devices",
    "description": "the bench's simulated devices: SIM:DEVICE -> values",
    "type": "object",
    "properties": {"devices": {"type": "object", "additionalProperties": {"type": "object"}}},
}
_TICK_FORMAT = ('{"tick":%d,"iteration":%d,"lateness_ms":%.4f,"duration_ms":%.4f,'
                '"overrun":%s,"failed":%s}')


@dataclass(frozen=True)
class RecordingSettings:
    """What ``--record`` and its options ask for.

    ``sample_hz``: field samples per second (None: the fastest loop's rate, at most 50).
    ``options``: recorder options as ``RECORDER.KEY`` -> value (``can.format`` -> ``blf``).
    """

    path: Path
    rotation: Rotation = field(default_factory=Rotation)
    sample_hz: float | None = None
    options: Mapping[str, str] = field(default_factory=dict)

    def base(self) -> Path:
        """The recording's path without ``.mcap``: other recorders name their files after it."""
        return self.path.with_name(self.path.name[: -len(MCAP_SUFFIX)])


@dataclass(frozen=True)
class RecorderRequest:
    """What a recorder of the ``ladder.recorders`` group is given: where its files go, how they
    rotate, and its own options (``--record-option NAME.KEY=VALUE`` without ``NAME.``)."""

    base: Path
    rotation: Rotation
    options: Mapping[str, str]
    #: Called (from any thread) when the recorder stops writing on its own (a full disk): the
    #: run is told, with a toast.
    on_problem: Callable[[str], None] | None = None

    def stream_path(self, suffix: str) -> Path:
        """``run.mcap`` and ``".can0.log"`` -> ``run.can0.log``."""
        return self.base.with_name(self.base.name + suffix)

    def part_files(self, path: Path) -> PartFiles:
        """The rotating parts of a stream at ``path`` (see :mod:`ladder.recording.files`)."""
        return PartFiles(path, self.rotation)


def check_settings(settings: RecordingSettings) -> dict[str, Any]:
    """Check a recording's settings before anything starts; the registered recorder factories
    by name. A :class:`LadderError` names what is wrong (the path, an option) and what there is."""
    path = settings.path
    if path.suffix.lower() != MCAP_SUFFIX or len(path.name) <= len(MCAP_SUFFIX):
        raise LadderError(f"--record {str(path)!r}: expected a file name ending in {MCAP_SUFFIX}")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise LadderError(f"--record {str(path)!r}: no such folder {str(folder)!r}")
    if path.is_dir():
        raise LadderError(f"--record {str(path)!r}: is a folder")
    if settings.sample_hz is not None and not (math.isfinite(settings.sample_hz) and settings.sample_hz > 0):
        raise LadderError(f"--record-hz: must be a positive number, got {settings.sample_hz!r}")
    factories = {name: load_registered(RECORDER_GROUP, name, f"recorder {name!r}") for name in registered(RECORDER_GROUP)}
    for key, value in settings.options.items():
        name, dot, option = key.partition(".")
        if not dot or name not in factories:
            known = ", ".join(f"{n}.{o}" for n, f in factories.items() for o in getattr(f, "OPTIONS", {})) or "none"
            raise LadderError(f"--record-option {key}={value}: no recorder offers {key!r} (options: {known})")
        offered = getattr(factories[name], "OPTIONS", {})
        if option not in offered:
            known = ", ".join(f"{name}.{o}" for o in offered) or "none"
            raise LadderError(f"--record-option {key}={value}: recorder {name!r} has no option {option!r} "
                              f"(options: {known})")
        check = getattr(factories[name], "check_option", None)
        if check is not None:
            try:
                check(option, value)
            except ValueError as error:
                raise LadderError(f"--record-option {key}={value}: {error}") from None
    return factories


def _json_type(value: Any) -> str | list[str]:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, str):
        return "string"
    return ["number", "string", "boolean", "null", "object", "array"]


def field_descriptions(cart_class: type) -> list[dict[str, Any]]:
    """Each IO field's name, kind, unit, type (of its default) and description."""
    return [
        {"name": item.name, "kind": item.kind.value, "unit": item.unit, "type": type(item.default).__name__,
         "description": item.description,
         **({"stale_after_ms": item.stale_after_ms} if item.stale_after_ms is not None else {})}
        for item in fields_of(cart_class)
    ]


def fields_schema(cart_class: type) -> dict[str, Any]:
    properties = {}
    for item in fields_of(cart_class):
        text = item.description or item.kind.value
        json_type = _json_type(item.default)
        if item.kind is FieldKind.LOWER_IO and isinstance(json_type, str):
            json_type = [json_type, "null"]  # null: unknown, its device lost
        properties[item.name] = {
            "type": json_type,
            "description": f"{text} [{item.unit}]" if item.unit else text,
            "x-ladder-kind": item.kind.value,
            "x-ladder-unit": item.unit,
        }
    return {"title": f"ladder.Fields {cart_class.__name__}", "description": "the cart's IO fields",
            "type": "object", "properties": properties}


@dataclass
class RecordingReport:
    """What a recording wrote: files, sizes, messages, what it cost and what it dropped."""

    files: list[Path]
    bytes: int
    duration_s: float
    messages: dict[str, int]
    cpu_s: float
    dropped_ticks: dict[str, int]
    recorders: dict[str, dict[str, Any]]
    problems: list[str]

    @property
    def bytes_per_hour(self) -> float:
        return self.bytes / max(self.duration_s, 1e-9) * 3600.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "files": [str(path) for path in self.files],
            "bytes": self.bytes,
            "bytes_per_hour": self.bytes_per_hour,
            "duration_s": self.duration_s,
            "messages": dict(self.messages),
            "cpu_s": self.cpu_s,
            "cpu_percent": 100.0 * self.cpu_s / max(self.duration_s, 1e-9),
            "dropped_ticks": dict(self.dropped_ticks),
            "recorders": self.recorders,
            "problems": list(self.problems),
        }

    def describe(self) -> str:
        """A few lines for the end of a run."""
        mcap_parts = [path for path in self.files if path.suffix == MCAP_SUFFIX]
        total_messages = sum(self.messages.values())
        lines = [
            f"recording {mcap_parts[-1] if mcap_parts else '(none)'}: {len(mcap_parts)} part(s), "
            f"{_megabytes(self.bytes)} in {self.duration_s:.1f} s ({_megabytes(self.bytes_per_hour)}/h), "
            f"{total_messages} messages; its threads used {self.cpu_s * 1000:.0f} ms CPU "
            f"({100.0 * self.cpu_s / max(self.duration_s, 1e-9):.2f} % of one core)"
        ]
        for name, report in self.recorders.items():
            files = report.get("files") or []
            lines.append(f"  {name}: {', '.join(str(f) for f in files) or 'no file'}"
                         + (f" ({report['summary']})" if report.get("summary") else ""))
        dropped = {name: count for name, count in self.dropped_ticks.items() if count}
        if dropped:
            lines.append("  ticks not recorded (buffer full): "
                         + ", ".join(f"{name} {count}" for name, count in dropped.items()))
        lines += [f"  problem: {problem}" for problem in self.problems]
        return "\n".join(lines)


def _megabytes(count: float) -> str:
    return f"{count / 1e6:.2f} MB"


class Recording:
    """Records a host's run (see the module docstring). ``start()`` before ``host.start()``,
    ``stop()`` after ``host.stop()``.

    ``run_info``: what the run is (command, target, config, scenario), kept as metadata.
    ``device_source``: a callable returning ``[(time.monotonic(), {device: values})]`` since its
    last call (a bench's ``take_samples``), polled every 0.1 s; or push samples with
    :meth:`add_devices`. ``recorders``: also start the ``ladder.recorders`` group's recorders.
    """

    def __init__(
        self,
        host: Any,
        settings: RecordingSettings,
        *,
        run_info: Mapping[str, Any] | None = None,
        device_source: Callable[[], Sequence[tuple[float, Mapping[str, Mapping[str, Any]]]]] | None = None,
        recorders: bool = True,
    ) -> None:
        self.host = host
        self.settings = settings
        self._factories = check_settings(settings) if recorders else {}
        self.run_id = uuid.uuid4().hex
        self.stream = McapStream(PartFiles(settings.path, settings.rotation), self.run_id)
        self.cart_class = host.cart_class
        self._runners = host.runners
        self._fields = [item.name for item in fields_of(self.cart_class)]
        fastest_ms = min((runner.parameters.interval_ms for runner in self._runners), default=20.0)
        self.sample_hz = settings.sample_hz or min(DEFAULT_MAX_SAMPLE_HZ, 1000.0 / fastest_ms)
        self._fastest_interval_s = fastest_ms / 1000.0
        self._run_info = dict(run_info or {})
        self._device_source = device_source
        self._toasts: collections.deque[Any] = collections.deque(maxlen=OTHER_BUFFER)
        self._events: collections.deque[tuple[int, dict[str, Any]]] = collections.deque(maxlen=OTHER_BUFFER)
        self._devices: collections.deque[tuple[int, Mapping[str, Any]]] = collections.deque(maxlen=OTHER_BUFFER)
        self._writes: collections.deque[Any] = collections.deque(maxlen=OTHER_BUFFER)
        self._remove_write_listener: Callable[[], None] | None = None
        self._last_serial: dict[str, int | None] = {runner.name: None for runner in self._runners}
        self.dropped_ticks: dict[str, int] = {runner.name: 0 for runner in self._runners}
        self._recorders: dict[str, Any] = {}
        self._recorder_reports: dict[str, dict[str, Any]] = {}
        self.problems: list[str] = []
        self._unsubscribe: Callable[[], None] | None = None
        self._unsubscribe_stale: Callable[[], None] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._offset_ns = 0
        self._started_monotonic = 0.0
        self._loops_seen = False
        self._stopped_event_written = False
        self._last_diagnostics = -math.inf
        self._last_devices = -math.inf
        self._diagnostics_errors = 0
        self._thread_cpu_s = 0.0
        self._failed = False
        self._report: RecordingReport | None = None

    # --- from other threads -------------------------------------------------------------------

    def add_event(self, kind: str, text: str, *, step: int | None = None,
                  detail: Mapping[str, Any] | None = None, at_monotonic: float | None = None) -> None:
        """An event on ``/ladder/events`` (a script write, a scenario step or fault), at
        ``at_monotonic`` (``time.monotonic()``; default now). Any thread."""
        at_ns = time.monotonic_ns() if at_monotonic is None else round(at_monotonic * 1e9)
        self._events.append((at_ns, {"kind": kind, "text": text, "step": step, "detail": dict(detail or {})}))

    def _add_stale_event(self, event: Any) -> None:
        """A field gone stale (``ladder.host.FieldStale``), told on the loop thread that found it."""
        self.add_event("stale", event.text, detail={
            "field": event.name, "last_value": plain_value(event.last_value), "default": plain_value(event.default),
            "stale_after_ms": event.stale_after_ms,
        })

    def add_devices(self, at_monotonic: float, devices: Mapping[str, Mapping[str, Any]]) -> None:
        """Simulated devices' states sampled at ``at_monotonic``, on ``/ladder/devices``. Any thread."""
        self._devices.append((round(at_monotonic * 1e9), devices))

    # --- life ---------------------------------------------------------------------------------

    def start(self) -> Recording:
        """Open the first part, start the other recorders, attach to the host's loops and toasts."""
        stream = self.stream
        stream.declare(TOPIC_FIELDS, f"ladder.Fields.{self.cart_class.__name__}", fields_schema(self.cart_class))
        for runner in self._runners:
            stream.declare(TOPIC_LOOPS + runner.name, "ladder.LoopTick", TICK_SCHEMA)
        stream.declare(TOPIC_TOASTS, "foxglove.Log", TOAST_SCHEMA)
        stream.declare(TOPIC_DIAGNOSTICS, "ladder.Diagnostics", DIAGNOSTICS_SCHEMA)
        stream.declare(TOPIC_EVENTS, "ladder.Event", EVENT_SCHEMA)
        stream.declare(TOPIC_DEVICES, "ladder.Devices", DEVICES_SCHEMA)
        self._offset_ns = time.time_ns() - time.monotonic_ns()
        self._started_monotonic = time.monotonic()
        stream.set_metadata("ladder.run", {
            "cart": self.cart_class.__name__,
            "cart_class": f"{self.cart_class.__module__}:{self.cart_class.__qualname__}",
            "fields": compact_json(field_descriptions(self.cart_class)).decode(),
            "loops": compact_json([{"name": runner.name, "interval_ms": runner.parameters.interval_ms}
                                   for runner in self._runners]).decode(),
            "sample_hz": f"{self.sample_hz:g}",
            "started_ns": str(time.monotonic_ns() + self._offset_ns),
            **{key: str(value) for key, value in self._run_info.items() if value is not None},
        })
        try:
            stream.open()
        except OSError as error:
            raise LadderError(f"--record {str(self.settings.path)!r}: cannot write it: {error}") from None
        self._start_recorders()
        for runner in self._runners:
            runner.tick_sink = collections.deque(maxlen=TICK_BUFFER)
        self._unsubscribe = self.host.toasts.subscribe(self._toasts.append)
        self._unsubscribe_stale = self.host.add_stale_listener(self._add_stale_event)
        # On the writer's thread (a loop's, the dashboard's): one append, the rest on ours.
        self._remove_write_listener = self.host.add_write_listener(self._writes.append)
        self._thread = threading.Thread(target=self._run, name="ladder-recording", daemon=True)
        self._thread.start()
        logger.info("recording to %s (fields at %g Hz)", self.settings.path, self.sample_hz)
        return self

    def _start_recorders(self) -> None:
        base = self.settings.base()
        for name, factory in self._factories.items():
            options = {key.partition(".")[2]: value for key, value in self.settings.options.items()
                       if key.partition(".")[0] == name}
            try:
                recorder = factory(RecorderRequest(base, self.settings.rotation, options, self._tell))
                recorder.start()
            except Exception as error:  # noqa: BLE001 - the run goes on without that recorder
                problem = f"recorder {name!r} could not start: {type(error).__name__}: {error}"
                logger.error("recording: %s", problem)
                self.problems.append(problem)
                continue
            self._recorders[name] = recorder

    def stop(self) -> RecordingReport:
        """Write what is left, end the last part with the loops' statistics, stop the other
        recorders; returns what was written. Idempotent."""
        if self._report is not None:
            return self._report
        for name, recorder in self._recorders.items():
            try:
                self._recorder_reports[name] = dict(recorder.stop() or {})
            except Exception as error:  # noqa: BLE001 - the others still stop
                problem = f"recorder {name!r} failed to stop: {type(error).__name__}: {error}"
                logger.error("recording: %s", problem)
                self.problems.append(problem)
        self.host.toasts.flush(1.0)
        if self._unsubscribe is not None:
            self._unsubscribe()
        if self._unsubscribe_stale is not None:
            self._unsubscribe_stale()
        if self._remove_write_listener is not None:
            self._remove_write_listener()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10.0)
            if self._thread.is_alive():
                self.problems.append("the recording thread did not end within 10 s")
        for runner in self._runners:
            runner.tick_sink = None
        duration = time.monotonic() - self._started_monotonic
        files = self.stream.parts()
        cpu = self._thread_cpu_s
        for report in self._recorder_reports.values():
            files += [Path(path) for path in report.get("files", [])]
            cpu += float(report.get("cpu_s", 0.0))
        # What is on disk, whatever stopped a writer half way (a full disk) and what it counted.
        total = sum(path.stat().st_size for path in files if path.is_file())
        self._report = RecordingReport(files, total, duration, dict(self.stream.messages_by_topic), cpu,
                                       dict(self.dropped_ticks), self._recorder_reports, self.problems)
        return self._report

    # --- the recording thread -----------------------------------------------------------------

    def _run(self) -> None:
        cpu_started = time.thread_time()
        interval = 1.0 / self.sample_hz
        next_at = time.monotonic()
        phased = False
        try:
            while True:
                self._cycle()
                now = time.monotonic()
                if not phased and self._loops_seen:
                    # Half a period of the fastest loop after its ticks: it is asleep then.
                    origin = min(runner.origin_ns for runner in self._runners) / 1e9
                    fastest = self._fastest_interval_s
                    next_at = origin + fastest / 2 + math.ceil((now - origin - fastest / 2) / interval) * interval
                    phased = True
                else:
                    next_at += interval
                    if next_at < now - interval:
                        next_at = now  # behind (a loaded machine): no burst to catch up
                if self._stop.wait(max(0.0, next_at - time.monotonic())):
                    break
            self._cycle(final=True)
            self._close()
        except Exception as error:  # noqa: BLE001 - a recording that fails ends; the cart runs on
            self._failed = True
            problem = f"recording stopped: {type(error).__name__}: {error}"
            logger.exception("recording %s: %s", self.settings.path, problem)
            self.problems.append(problem)
            self._tell(problem)
            for runner in self._runners:
                runner.tick_sink = None
            try:
                self.stream.close()
            except Exception:  # noqa: BLE001 - closing what can be closed
                pass
        finally:
            self._thread_cpu_s = time.thread_time() - cpu_started

    def _tell(self, problem: str) -> None:
        """A toast (ERROR) for a recording that stopped writing while the run goes on."""
        try:
            self.host.toasts.post(problem, None, level="error")
        except Exception:  # noqa: BLE001 - telling must not take the recorder down too
            logger.exception("recording: could not post a toast")

    def _wall_ns(self, monotonic_ns: int) -> int:
        return monotonic_ns + self._offset_ns

    def _cycle(self, final: bool = False) -> None:
        host = self.host
        now = time.monotonic()
        if not self._loops_seen and host.running:
            self._loops_seen = True
            origin_ns = min(runner.origin_ns for runner in self._runners) if self._runners else time.monotonic_ns()
            self.stream.set_metadata("ladder.origin", {"loops_started_ns": str(self._wall_ns(origin_ns))})
            self._events.appendleft((origin_ns, {"kind": "start", "text": "loops started", "step": None,
                                                 "detail": {}}))
        self._drain_ticks()
        cart = host.cart
        running = host.running
        # The loops stopping (or the recording ending first): one last sample, the state then.
        last = self._loops_seen and not self._stopped_event_written and (final or not running)
        if self._loops_seen and cart is not None and (running or last):
            self._sample_fields(cart)
            if now - self._last_diagnostics >= DIAGNOSTICS_INTERVAL_S or last:
                self._last_diagnostics = now
                self._sample_diagnostics(cart)
            if self._device_source is not None and (now - self._last_devices >= DEVICES_INTERVAL_S or last):
                self._last_devices = now
                try:
                    for at, devices in self._device_source():
                        self.add_devices(at, devices)
                except Exception as error:  # noqa: BLE001 - the devices are gone (a stop): no sample
                    logger.debug("recording: device samples: %s", error)
        if last:
            self._stopped_event_written = True
            self.add_event("stop", "loops stopped" if not running else "recording stopped")
        elif final and self._loops_seen and cart is not None:
            self._sample_diagnostics(cart)  # after shutdown(): how the devices were left
        self._drain_toasts()
        self._drain_writes()
        self._drain_events()
        self._drain_devices()
        self.stream.maintain()

    def _drain_ticks(self) -> None:
        write = self.stream.write_encoded
        offset = self._offset_ns
        for runner in self._runners:
            sink = runner.tick_sink
            if sink is None:
                continue
            topic = TOPIC_LOOPS + runner.name
            interval_ns = runner.interval_ns
            last = self._last_serial[runner.name]
            while True:
                try:
                    serial, iteration, due_ns, started_ns, finished_ns, failed = sink.popleft()
                except IndexError:
                    break
                if last is not None and serial > last + 1:
                    self.dropped_ticks[runner.name] += serial - last - 1
                last = serial
                data = _TICK_FORMAT % (
                    serial, iteration, (started_ns - due_ns) / 1e6, (finished_ns - started_ns) / 1e6,
                    "true" if finished_ns > due_ns + interval_ns else "false", "true" if failed else "false",
                )
                write(topic, started_ns + offset, data.encode())
            self._last_serial[runner.name] = last

    def _sample_fields(self, cart: Any) -> None:
        values = {name: plain_value(getattr(cart, name)) for name in self._fields}
        self.stream.write(TOPIC_FIELDS, self._wall_ns(time.monotonic_ns()), values)

    def _sample_diagnostics(self, cart: Any) -> None:
        try:
            devices = {str(name): dict(values) for name, values in cart.diagnostics().items()}
        except Exception as error:  # noqa: BLE001 - a plugin's diagnostics() failing: noted once
            self._diagnostics_errors += 1
            if self._diagnostics_errors == 1:
                logger.warning("recording: cart.diagnostics() failed: %s: %s (not recorded while it fails)",
                               type(error).__name__, error)
            return
        self.stream.write(TOPIC_DIAGNOSTICS, self._wall_ns(time.monotonic_ns()), {"devices": devices})

    def _drain_toasts(self) -> None:
        while True:
            try:
                toast = self._toasts.popleft()
            except IndexError:
                return
            log_ns = round(toast.time * 1e9)
            self.stream.write(TOPIC_TOASTS, log_ns, {
                "timestamp": {"sec": log_ns // 1_000_000_000, "nsec": log_ns % 1_000_000_000},
                "level": LOG_LEVELS.get(toast.level, 2),
                "message": toast.text,
                "name": toast.loop or "cart",
                "file": "",
                "line": 0,
                "loop": toast.loop,
                "count": toast.count,
            })

    def _drain_writes(self) -> None:
        while True:
            try:
                write = self._writes.popleft()
            except IndexError:
                return
            value, previous = plain_value(write.value), plain_value(write.previous)
            self._events.append((write.time_ns, {
                "kind": "write", "text": f"{write.name} = {value!r} ({write.source})", "step": None,
                "detail": {"field": write.name, "value": value, "previous": previous, "source": write.source},
            }))

    def _drain_events(self) -> None:
        while True:
            try:
                at_ns, event = self._events.popleft()
            except IndexError:
                return
            self.stream.write(TOPIC_EVENTS, self._wall_ns(at_ns), event)

    def _drain_devices(self) -> None:
        while True:
            try:
                at_ns, devices = self._devices.popleft()
            except IndexError:
                return
            state = {name: {key: plain_value(value) for key, value in values.items()} for name, values in devices.items()}
            self.stream.write(TOPIC_DEVICES, self._wall_ns(at_ns), {"devices": state})

    def _close(self) -> None:
        try:
            stats = {name: loop.as_dict() for name, loop in self.host.stats().items()}
        except Exception as error:  # noqa: BLE001 - the file still ends properly
            stats = {"error": str(error)}
        self.stream.close({"ladder.end": {
            "ended_ns": str(time.time_ns()),
            "loops": compact_json(stats).decode(),
            "dropped_ticks": compact_json(self.dropped_ticks).decode(),
        }})
