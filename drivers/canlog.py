"""The CAN log of a recording: every frame on each CAN bus the cart opens, in a python-can log
file that CAN tools read (candump ``.log`` by default; ``.blf`` or ``.asc`` on request).

Registered in the ``ladder.recorders`` entry point group as ``can``: ``ladder run|bench --record
R.mcap`` starts it with the recording's base path before the cart's ``init()``, so the SDO
configuration of the drives is in the log too. While it runs, the first bus
:func:`drivers.canbus.open_can_bus` opens on a channel gets a listening bus of its own on that
channel (a tap), with its own thread, which reads in batches every 50 ms and writes
``R.<channel>.log`` in time order (a frame is held for up to :data:`REORDER_S` in case one stamped
earlier is still on its way). A tap hears every frame on the wire: the other nodes' and those this process
sends, periodic ones included (it is another bus object on ``virtual``, another socket on
SocketCAN, which loops back this machine's frames, including those the kernel's broadcast
manager sends, and another member of the group on ``udp_multicast``). So nothing in the
drivers' send or receive path changes, and no file is written on their threads.

Direction: SocketCAN marks the frames sent from this machine (``T`` at the end of a candump line,
"Tx" in BLF); the other interfaces report every frame the tap heard as received (``R``): on
``virtual`` the CAN ids tell who sent what (SYNC 0x080, RPDOs and the controller's heartbeat are
the cart's). A bus opened before the recording started (a bench's simulators) is heard through
the tap on its channel, not tapped itself. An interface that cannot open a second handle on a
channel gets no log, with a warning naming it.

Parts rotate like the MCAP file's (see ``ladder.recording.files``): at the size or age limit the
log becomes ``R.<channel>.0001.log`` and so on, the oldest removed past the count kept.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import re
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import can

from drivers.canbus import CanBusSettings, observe_opened_buses
from drivers.canhub import INTERFACE as HUB_INTERFACE

logger = logging.getLogger("ladder.drivers.canlog")

#: Log formats offered (``--record-option can.format=...``): python-can's writers for them.
FORMATS = {"log": ".log", "blf": ".blf", "asc": ".asc"}
#: How often a tap reads what its bus received and writes it.
BATCH_S = 0.05
#: How long a frame waits for others stamped before it. On ``virtual`` (and across a hub) a frame
#: is stamped on its sender's thread before it is queued, so a sender held up between the two
#: (seen: 17 ms on a loaded machine) delivers it after frames stamped later.
REORDER_S = 0.5
_RECEIVE_WAIT_S = 0.2


def _file_label(channel: Any) -> str:
    """A channel as a part of a file name: ``can0``, ``diff-drive-bench``."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", str(channel)).strip("._") or "can"


#: The log formats made of lines (a write cut short leaves a torn last line to cut away).
_TEXT_FORMATS = (".log", ".asc")


def _cut_to_whole_lines(path: Path) -> None:
    """Cut ``path`` back to its last complete line (a full disk tore the one after it)."""
    with open(path, "rb+") as file:
        data = file.read()
        end = data.rfind(b"\n") + 1
        if end < len(data):
            file.truncate(end)
            logger.warning("CAN log %s: its last line was torn (the disk filled?): cut back to the line before",
                           path)


class _RotatingCanLog:
    """One channel's log file, in parts (``request.part_files``); written by one thread."""

    def __init__(self, files: Any) -> None:
        self.files = files
        self.finished_bytes = 0
        self._writer: Any = None
        self._opened_at = 0.0

    def open(self) -> None:
        self.files.clear_previous()
        self._open_part()

    def _open_part(self) -> None:
        self._writer = can.Logger(self.files.current)
        self._opened_at = time.monotonic()

    def write(self, message: can.Message) -> None:
        self._writer.on_message_received(message)

    def size(self) -> int:
        return int(self._writer.file_size() or 0) if self._writer is not None else 0

    def rotate_if_due(self) -> None:
        """Start the next part when this one is full (checked once per batch, not per frame)."""
        if self._writer is None:
            return
        size = self.size()
        if self.files.rotation.due(size, time.monotonic() - self._opened_at):
            self._writer.stop()
            self.finished_bytes += self.files.current.stat().st_size
            self._writer = None
            self.files.retire_current()
            self._open_part()

    def close(self, after_error: bool = False) -> int:
        """Close the last part; returns the bytes of every part written. ``after_error``: a write
        failed (a full disk), so a text log is cut back to its last whole line."""
        current = self.files.current
        if self._writer is not None:
            writer, self._writer = self._writer, None
            try:
                writer.stop()
            except OSError:
                if not after_error:
                    raise
        if after_error and current.suffix in _TEXT_FORMATS and current.is_file():
            _cut_to_whole_lines(current)
        return self.finished_bytes + (current.stat().st_size if current.exists() else 0)


class _Tap:
    """A listening bus on one channel and the thread that writes what it hears."""

    def __init__(self, settings: CanBusSettings, log: _RotatingCanLog,
                 on_problem: Callable[[str], None] | None = None) -> None:
        self.settings = settings
        self.log = log
        self.on_problem = on_problem
        self.frames = 0
        self.cpu_s = 0.0
        self.bytes = 0
        self.error: str | None = None
        self._bus: can.BusABC | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def description(self) -> str:
        return f"{self.settings.interface}:{self.settings.channel}"

    def start(self) -> None:
        """Open the listening bus and the log; raises what opening them raised."""
        listening = replace(self.settings, receive_own_messages=False)
        self._bus = can.Bus(ignore_config=True, **listening.bus_arguments())
        try:
            self.log.open()
        except BaseException:
            self._bus.shutdown()
            raise
        self._thread = threading.Thread(target=self._run, name=f"ladder-canlog-{self.settings.channel}",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        bus = self._bus
        assert bus is not None
        cpu_started = time.thread_time()
        # (stamp, arrival order, monotonic arrival time, frame): the earliest stamp first.
        held: list[tuple[float, int, float, can.Message]] = []
        arrivals = itertools.count()
        newest_stamp = -float("inf")
        try:
            while True:
                stopping = self._stop.is_set()
                message = bus.recv(0 if stopping else _RECEIVE_WAIT_S)
                arrived = time.monotonic()
                while message is not None:
                    heapq.heappush(held, (message.timestamp, next(arrivals), arrived, message))
                    newest_stamp = max(newest_stamp, message.timestamp)
                    message = bus.recv(0)
                # Out once a frame stamped REORDER_S later came, or it waited REORDER_S itself.
                written = 0
                while held and (stopping or held[0][0] <= newest_stamp - REORDER_S
                                or held[0][2] <= arrived - REORDER_S):
                    self.log.write(heapq.heappop(held)[3])
                    written += 1
                self.frames += written
                if stopping:
                    break  # what came before the stop is written (in this part: none opens empty)
                self.log.rotate_if_due()
                self._stop.wait(BATCH_S)
        except Exception as error:  # noqa: BLE001 - the log ends; the cart's own bus is not touched
            self.error = f"{type(error).__name__}: {error}"
            logger.error("CAN log of %s stopped: %s", self.description, self.error)
            if self.on_problem is not None:
                self.on_problem(f"CAN log of {self.description} stopped: {self.error}")
        finally:
            try:
                self.bytes = self.log.close(after_error=self.error is not None)
            except Exception as error:  # noqa: BLE001 - reported with the others
                self.error = self.error or f"closing the log: {type(error).__name__}: {error}"
                logger.error("CAN log of %s: closing the log failed: %s", self.description, error)
            self.cpu_s = time.thread_time() - cpu_started

    def stop(self) -> None:
        """Write what was received up to now, close the log and the listening bus."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            if self._thread.is_alive():
                self.error = self.error or "the log's thread did not end within 5 s"
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except (can.CanError, OSError) as error:
                logger.debug("CAN log of %s: closing the listening bus: %s", self.description, error)
            self._bus = None


class CanLogRecorder:
    """The ``can`` recorder of a recording (see the module docstring).

    ``request`` is a ``ladder.recording.RecorderRequest``: the recording's base path, its
    rotation, and this recorder's options (``format``).
    """

    OPTIONS: Mapping[str, str] = {"format": "the CAN log's format: log (candump, default), blf or asc"}

    @staticmethod
    def check_option(name: str, value: str) -> None:
        """Raise ValueError for a value the option does not take."""
        if name == "format" and value not in FORMATS:
            raise ValueError(f"unknown CAN log format {value!r} (formats: {', '.join(FORMATS)})")

    def __init__(self, request: Any) -> None:
        self.request = request
        self.format = request.options.get("format", "log")
        self.check_option("format", self.format)
        self._taps: dict[tuple[str, str], _Tap] = {}
        self._lock = threading.Lock()
        self._end_observing: Any = None
        self.problems: list[str] = []

    def start(self) -> None:
        """From now on, tap every channel a bus is opened on."""
        self._end_observing = observe_opened_buses(self._opened)

    def _opened(self, settings: CanBusSettings, bus: can.BusABC) -> None:
        key = (settings.interface, str(settings.channel))
        with self._lock:
            if key in self._taps or self._end_observing is None:
                return
            path = self._path_for(settings)
            tap = _Tap(settings, _RotatingCanLog(self.request.part_files(path)),
                       getattr(self.request, "on_problem", None))
            self._taps[key] = tap
        try:
            tap.start()
        except Exception as error:  # noqa: BLE001 - no log for this bus; the cart runs on
            tap.error = f"{type(error).__name__}: {error}"
            problem = f"no CAN log of {tap.description}: cannot open a listening bus there ({tap.error})"
            self.problems.append(problem)
            logger.warning("recording: %s", problem)
            return
        logger.info("recording: CAN frames of %s to %s", tap.description, path)

    def _path_for(self, settings: CanBusSettings) -> Path:
        # A CAN hub's socket is named after the channel it carries, in a directory new each run.
        channel = Path(str(settings.channel)).stem if settings.interface == HUB_INTERFACE else settings.channel
        label = _file_label(channel)
        suffix = FORMATS[self.format]
        taken = {tap.log.files.path for tap in self._taps.values()}
        path = self.request.stream_path(f".{label}{suffix}")
        if path in taken:
            path = self.request.stream_path(f".{_file_label(settings.interface)}-{label}{suffix}")
        return path

    def stop(self) -> dict[str, Any]:
        """Stop tapping; write and close every log. Returns its files, bytes, CPU and frames."""
        with self._lock:
            end, self._end_observing = self._end_observing, None
            taps = list(self._taps.values())
        if end is not None:
            end()
        files: list[str] = []
        for tap in taps:
            tap.stop()
            files += [str(path) for path in tap.log.files.written()]
            if tap.error and tap.error not in " ".join(self.problems):
                self.problems.append(f"CAN log of {tap.description}: {tap.error}")
        summary = ", ".join(f"{tap.frames} frames on {tap.description}" for tap in taps) or "no CAN bus opened"
        return {
            "files": files,
            "bytes": sum(tap.bytes for tap in taps),
            "cpu_s": sum(tap.cpu_s for tap in taps),
            "frames": {tap.description: tap.frames for tap in taps},
            "summary": summary,
            "problems": list(self.problems),
        }
