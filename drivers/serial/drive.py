"""A velocity drive on one axis of an ODrive controller over pyserial (ASCII protocol,
:mod:`drivers.serial.protocol`).

Firmware: 0.5.4 up to the last 0.5.x (0.5.6). ``open()`` reads ``fw_version_major``,
``_minor`` and ``_revision`` before it sends any command and refuses other versions with
:class:`FirmwareNotSupportedError`: before 0.5.4 some replies differ (``r axis0.error`` answered
``0d``, ``w axis0.requested_state 8`` answered ``not implemented``), before 0.5.2 there is no
``sc``, before 0.5 velocities were counts/s; 0.6 reports faults in ``axis0.active_errors``, which
this driver does not read. The same check runs again whenever the port is reopened.

As with the Modbus drive, ``write()`` hands the commands to a background exchange and wakes it;
``read()`` takes what it last published. One exchange is a few short transactions at the port's
baud rate (each ~2 ms round trip on a pty), too long to do inside a 20 ms tick without eating a
large share of it, and a silent controller would cost a timeout every tick.

Each transaction is one write of at most one command that answers only on error (``v`` or
``w``; ``sc`` answers nothing, ever, and may go first), then one query (``f`` or ``r``) whose
reply ends it. The firmware answers lines in order, so an error line before the query's reply is
the earlier command's: it is raised as :class:`~drivers.serial.protocol.CommandRejectedError`
for that command once the exchange has read everything else, and never parsed as the answer to
the query. A second error line, or an error line that nothing follows within the port timeout,
is the query's own. After a timeout or a garbled line, replies to earlier requests may still be
on their way; so the port is first brought back in step with a fence, ``f <n>`` with a motor
number no controller has, which the firmware answers ``invalid motor <n>`` and nothing else:
every line before that reply is read past (a drive wanted disabled is sent idle at zero ahead
of the fence, unchecked, so that it gets it even while the line is noisy). ``open()`` and every
reopen begin with a fence too. The exchange is::

    [sc] [w axis<m>.requested_state <s>;] r axis<m>.current_state; r axis<m>.error
                                    every ``status_every`` exchanges, whenever the state is
                                    written or a reset is sent, and until a status read
                                    succeeded (a failing status read fails every exchange)
    r axis<m>.requested_state       then, when the axis is not in the wanted state, has no
                                    error and nothing was written: 0 means nothing is pending,
                                    so the wanted state is written again
    v <m> <turns/s>; f <m>          every exchange: velocity command, feedback

``axis<m>.requested_state`` is written only when the wanted axis state (idle, or closed loop for
ENABLED and QUICK_STOP) changes, when it is not known what the axis was last told (after
``open()``, a reopen or a refused write), or when the axis left the wanted state on its own
(e.g. it went idle on an error and ``sc`` cleared it while the host still wants it enabled):
the firmware ends its closed-loop handler on any write to it, disarming the motor and zeroing
the velocity integrator, so it is never re-sent while the axis is where it should be.

A garbage, partial or out-of-range reply is a :class:`~drivers.serial.protocol.ProtocolError`,
counted and kept as ``last_error``; a vanished port (its device gone, or read errors) is closed
and reopened in the background with backoff. Each kind of trouble is logged as a fault episode
(:class:`~drivers.base.FaultEpisode`): one WARNING when it starts, one INFO with counts once the
drive has been healthy for ``EPISODE_QUIET_S``.

No command edge is lost: every distinct wanted state a ``write()`` hands over is sent, in order,
one per exchange, even when the exchange is busy for several ticks; a fault reset is kept until
an exchange carrying it succeeded. When the drive is lost (a link error closed the port, or
feedback is older than ``stale_after_s``) its commands are forgotten, the exchanges send only
idle at velocity zero, and it stays DISABLED until the host calls ``enable()`` again
(:class:`~drivers.base.CommandedDrive`).
This protocol has no quick stop of its own: QUICK_STOP holds closed loop at zero velocity (the
controller brakes on its velocity ramp) and reads as QUICK_STOP.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, ClassVar

import serial

from drivers.base import (
    CommandedDrive,
    DriveFault,
    DriveNotFoundError,
    DriverError,
    DriveState,
    FaultEpisode,
    WantedState,
)
from drivers.config import Range, setting, settings_from_mapping
from drivers.serial.protocol import (
    AXIS_CLOSED_LOOP,
    AXIS_IDLE,
    AXIS_STATE_NAMES,
    AXIS_UNDEFINED,
    CommandRejectedError,
    ProtocolError,
    decode_line,
    describe_axis_error,
    encode_line,
    error_reply,
    parse_axis_error,
    parse_axis_state,
    parse_feedback,
    parse_unsigned,
)

logger = logging.getLogger("ladder.drivers.serial")

#: Firmware versions this driver speaks: from (inclusive), to (exclusive).
SUPPORTED_FIRMWARE = ((0, 5, 4), (0, 6, 0))
#: A fault episode ends once the drive has been healthy for this long.
EPISODE_QUIET_S = 1.0
#: How often open() tries a controller that does not answer in step.
OPEN_ATTEMPTS = 3
#: The least time a write of a few lines may take before the port counts as stuck.
WRITE_TIMEOUT_S = 0.25
#: Fences are ``f <n>`` with a motor number no controller has; the firmware answers
#: ``invalid motor <n>`` and does nothing else, so the reply names the request it answers.
FIRST_FENCE = 1000
LAST_FENCE = 2**31
#: Lines read past (replies to earlier requests) before a fence counts as lost.
MOST_LINES_BEFORE_FENCE = 64


class SerialLinkError(DriverError):
    """The serial port is gone, cannot be opened, or the controller did not answer in time."""

    def __init__(self, message: str, kind: str = "no answer") -> None:
        super().__init__(message)
        self.kind = kind


class FirmwareNotSupportedError(DriveNotFoundError):
    """The controller runs a firmware version this driver does not speak; nothing was sent to it."""

    def __init__(self, message: str, version: tuple[int, int, int]) -> None:
        super().__init__(message)
        self.version = version


@dataclass(frozen=True)
class SerialDriveSettings:
    """A serial drive: its port, axis and timing."""

    RANGES: ClassVar[dict[str, Range]] = {
        "baudrate": Range(0, minimum_exclusive=True), "timeout_s": Range(0, minimum_exclusive=True),
        "stale_after_s": Range(0, minimum_exclusive=True), "reconnect_min_s": Range(0, minimum_exclusive=True),
        "reconnect_max_s": Range(0, minimum_exclusive=True), "status_every": Range(1),
    }

    port: str = setting(doc="the serial device: `/dev/ttyACM0` (USB) or a UART")
    name: str = setting("serial-drive", doc="its name in messages, logs and diagnostics")
    motor: int = setting(0, doc="the controller's axis: 0 or 1 (`axis0` / `axis1`)")
    baudrate: int = setting(115200, unit="bit/s", doc="the port's baud rate (a UART's line speed; a USB port ignores it)")
    checksum: bool = setting(True, doc="each request ends in a `*<n>` checksum: the firmware ignores one garbled on the line, and its replies carry one too (a wrong checksum in a reply is refused either way)")
    timeout_s: float = setting(0.05, unit="s", doc="how long a reply may take; none in time is a link error (the port is closed and reopened); writes get at least 0.25 s")
    stale_after_s: float = setting(0.25, unit="s", doc="feedback older than this (or the port lost): the drive reads OFFLINE and is lost, its commands forgotten, DISABLED until `enable()`")
    reconnect_min_s: float = setting(0.05, unit="s", doc="after a port that would not open, or a firmware refused, the next try waits this long, doubling after each failure up to `reconnect_max_s`; at most `reconnect_max_s`")
    reconnect_max_s: float = setting(2.0, unit="s", doc="the longest wait between reopen tries")
    status_every: int = setting(5, doc="the axis state and error are read every this many exchanges, and whenever the state is written or a reset is sent")

    def validate(self) -> None:
        if self.motor not in (0, 1):
            raise ValueError(f"motor: must be 0 or 1, got {self.motor}")
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError(
                f"reconnect_min_s: must be at most reconnect_max_s, got "
                f"{self.reconnect_min_s} and {self.reconnect_max_s}"
            )

    @classmethod
    def from_mapping(cls, mapping: Any, where: str = "serial drive") -> SerialDriveSettings:
        """Settings from a TOML table or dict; a clear :class:`ConfigError` on bad input."""
        return settings_from_mapping(cls, mapping, where)


@dataclass
class _Published:
    time: float = 0.0
    velocity_rpm: float = 0.0
    position_turns: float = 0.0
    axis_state: int = AXIS_IDLE
    error: int = 0


class _Trouble:
    """A fault episode that ends once no error of its kind was seen for ``EPISODE_QUIET_S``."""

    def __init__(self, who: str, what: str) -> None:
        self.episode = FaultEpisode(logger, who, what)
        self._last_error = 0.0

    def occurred(self, reason: str, kind: str) -> None:
        self._last_error = time.monotonic()
        self.episode.occurred(reason, kind)

    def healthy(self) -> None:
        if self.episode.active and time.monotonic() - self._last_error >= EPISODE_QUIET_S:
            self.episode.ended()


def _version_text(version: tuple[int, ...]) -> str:
    return ".".join(str(part) for part in version)


class SerialDrive(CommandedDrive):
    """One axis of an ODrive controller (firmware 0.5.4 to 0.5.x) on a serial port."""

    _logger = logger

    def __init__(self, settings: SerialDriveSettings) -> None:
        super().__init__()
        self.settings = settings
        self.name = settings.name
        self._axis = f"axis{settings.motor}"
        self._who = f"serial drive {settings.name!r} on {settings.port}"
        self._port: serial.Serial | None = None
        self._io_lock = threading.Lock()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # Handed over by write(), taken by the exchange (both under _lock):
        self._pending_rpm = 0.0
        self._wanted_states: deque[WantedState] = deque()  # not yet sent, oldest first
        self._wanted_in_force = WantedState.DISABLED
        self._resets_requested = 0
        self._resets_sent = 0
        self._link_losses = 0  # port closed on a link error; counted under _lock
        self._link_losses_seen = 0  # as of the last read()
        self._published = _Published()
        self._feedback = _Published()
        self._state = DriveState.OFFLINE
        self._fault: DriveFault | None = None
        self._exchanges = 0
        self._counters = {
            "errors": 0, "protocol_errors": 0, "link_errors": 0, "internal_errors": 0, "reopens": 0,
            "rejected_commands": 0, "state_writes": 0,
        }
        self._last_exchange_s = 0.0
        self._max_exchange_s = 0.0
        self.last_error: DriverError | None = None
        self.firmware: tuple[int, int, int] | None = None
        self._backoff_s = settings.reconnect_min_s
        self._sent_state: int | None = None  # what requested_state was last set to; None: unknown
        self._status_due = True  # state and error must be read by the next exchange
        self._in_step = False  # False: replies to earlier requests may still be on their way
        self._fence_number = FIRST_FENCE
        # Set by the exchange when the controller refused a velocity command: the axis was idled
        # and stays idle (FAULT) until reset_fault(); under _lock.
        self._velocity_refused: DriveFault | None = None
        self._protocol_trouble = _Trouble(self._who, "protocol errors")
        self._link_trouble = _Trouble(self._who, "link down")
        self._internal_trouble = _Trouble(self._who, "exchange failing")

    # --- port ------------------------------------------------------------------------

    def _open_port(self) -> None:
        try:
            # pyserial reports a write timeout when the timer ran out even if every byte was
            # written (a descheduled thread), so writes get more time than answers do.
            port = serial.Serial(
                self.settings.port, self.settings.baudrate, timeout=self.settings.timeout_s,
                write_timeout=max(self.settings.timeout_s, WRITE_TIMEOUT_S),
            )
        except (serial.SerialException, OSError, ValueError) as error:
            raise SerialLinkError(
                f"{self.name}: cannot open {self.settings.port}: {error}", "open failed"
            ) from error
        port.reset_input_buffer()
        self._port = port
        self._sent_state = None
        self._status_due = True
        self._in_step = False

    def _connect(self) -> None:
        """Open the port and check the controller's firmware before anything is sent to it."""
        self._open_port()
        try:
            self._get_in_step()
            self.firmware = self._check_firmware()
        except DriverError:
            self._close_port()
            raise

    def _check_firmware(self) -> tuple[int, int, int]:
        parts = []
        for part in ("major", "minor", "revision"):
            prop = f"fw_version_{part}"
            parts.append(parse_unsigned(self._transact(f"r {prop}"), prop, 255))
        version = (parts[0], parts[1], parts[2])
        oldest, too_new = SUPPORTED_FIRMWARE
        if version < oldest:
            needs = f"needs {_version_text(oldest)} or newer"
        elif version >= too_new:
            needs = (f"needs {_version_text(oldest)} up to {too_new[0]}.{too_new[1] - 1}.x; "
                     f"{too_new[0]}.{too_new[1]} reports faults in {self._axis}.active_errors")
        else:
            return version
        raise FirmwareNotSupportedError(
            f"{self._who}: firmware {_version_text(version)} is not supported ({needs})", version
        )

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def _send(self, *lines: str) -> None:
        assert self._port is not None
        data = b"".join(encode_line(line, self.settings.checksum) for line in lines)
        try:
            self._port.write(data)
        except (serial.SerialException, OSError) as error:
            raise SerialLinkError(
                f"{self.name}: write to {self.settings.port} failed: {error}", "port error"
            ) from error

    def _read_line(self, query: str) -> bytes:
        assert self._port is not None
        try:
            line = self._port.readline()
        except (serial.SerialException, OSError) as error:
            raise SerialLinkError(
                f"{self.name}: read from {self.settings.port} failed: {error}", "port error"
            ) from error
        if line and not line.endswith(b"\n"):
            raise ProtocolError(f"{self.name}: partial line {line[:40]!r} in answer to {query!r}")
        return line

    def _transact(
        self, query: str, after: str | None = None, first: tuple[str, ...] = (),
        rejections: list[CommandRejectedError] | None = None,
    ) -> bytes:
        """Send ``first`` (commands that never answer), ``after`` (one that answers only on error)
        and ``query``; return the query's reply line.

        An error line before the reply is ``after``'s: it is added to ``rejections`` (raised at
        once when there is no such list). A second error line, or one nothing follows within the
        port timeout, is the query's: raised as :class:`CommandRejectedError`.
        """
        self._send(*first, *((after,) if after else ()), query)
        unclaimed: str | None = None  # an error line that is after's if a reply follows it
        while True:
            line = self._read_line(query)
            if not line:
                if unclaimed is not None:
                    raise self._rejected(query, unclaimed)
                raise SerialLinkError(
                    f"{self.name}: no answer to {query!r} within {self.settings.timeout_s} s"
                )
            text, _ = decode_line(line)
            refusal = error_reply(text)
            if refusal is not None and after is not None and unclaimed is None:
                unclaimed = refusal
                continue
            if unclaimed is not None and after is not None:
                rejection = self._rejected(after, unclaimed)
                if rejections is None:
                    raise rejection
                rejections.append(rejection)
            if refusal is not None:
                raise self._rejected(query, refusal)
            return line

    def _get_in_step(self, first: tuple[str, ...] = ()) -> None:
        """Send ``first`` (unchecked) and a fence; read past every reply up to the fence's own.

        After a timeout or a garbled line, replies to earlier requests may still arrive and would
        be taken for the answers to the next ones. A garbled line on the way is a ProtocolError
        at once (the line is still noisy: try again next exchange).
        """
        fence = self._fence_number
        self._fence_number = fence + 1 if fence < LAST_FENCE else FIRST_FENCE
        query = f"f {fence}"
        self._send(*first, query)
        for skipped in range(MOST_LINES_BEFORE_FENCE):
            line = self._read_line(query)
            if not line:
                if skipped:
                    raise ProtocolError(f"{self.name}: out of step: {skipped} lines but no answer to {query!r}")
                raise SerialLinkError(f"{self.name}: no answer to {query!r} within {self.settings.timeout_s} s")
            text, _ = decode_line(line)
            if text == f"invalid motor {fence}":
                self._in_step = True
                return
        raise ProtocolError(f"{self.name}: out of step: no answer to {query!r} in {MOST_LINES_BEFORE_FENCE} lines")

    def _rejected(self, command: str, reply: str) -> CommandRejectedError:
        with self._lock:
            self._counters["rejected_commands"] += 1
        return CommandRejectedError(command, reply, self.name)

    # --- lifecycle -------------------------------------------------------------------

    def open(self) -> None:
        """Open the port, check the firmware and that the controller answers, start the exchange thread.

        A controller that does not answer in step is tried ``OPEN_ATTEMPTS`` times (one that just
        booted may garble its first line); a port that cannot be opened, or a firmware this
        driver does not speak, fails at once.
        """
        for attempt in range(1, OPEN_ATTEMPTS + 1):
            try:
                with self._io_lock:
                    self._connect()
                    self._exchange_once(WantedState.DISABLED, 0.0, False, status=True)
                break
            except FirmwareNotSupportedError:
                raise
            except DriverError as error:
                with self._io_lock:
                    self._close_port()
                cannot_open = isinstance(error, SerialLinkError) and error.kind == "open failed"
                if cannot_open or attempt == OPEN_ATTEMPTS:
                    raise DriveNotFoundError(
                        f"{self.name}: no controller on {self.settings.port}: {error}"
                    ) from error
                logger.debug("%s: open attempt %d failed: %s", self._who, attempt, error)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"serial-{self.name}", daemon=True)
        self._thread.start()
        self.read()

    def close(self) -> None:
        """Zero velocity and idle the axis (bounded by the port timeout), then close the port."""
        self._forget_commands()
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        with self._io_lock:
            if self._port is not None:
                try:
                    self._send(f"v {self.settings.motor} 0", f"w {self._axis}.requested_state {AXIS_IDLE}")
                except DriverError as error:
                    logger.warning("%s: could not idle the axis: %s", self._who, error)
            self._close_port()
        for trouble in (self._protocol_trouble, self._link_trouble, self._internal_trouble):
            trouble.episode.ended("ended at close")
        self._state = DriveState.OFFLINE

    # --- background exchange ---------------------------------------------------------

    def _exchange_once(self, wanted: WantedState, rpm: float, reset: bool, status: bool) -> None:
        motor = self.settings.motor
        rejections: list[CommandRejectedError] = []
        with self._lock:
            if reset:
                self._velocity_refused = None  # the host asked to try again
            refused = self._velocity_refused is not None
        wanted_axis = AXIS_IDLE if wanted is WantedState.DISABLED or refused else AXIS_CLOSED_LOOP
        velocity = rpm / 60.0 if wanted is WantedState.ENABLED and not refused else 0.0
        if not self._in_step:
            # Idle at zero is safe to send blind: a drive out of step and wanted disabled gets it
            # even while every reply is garbled. It is written again, checked, once in step.
            blind = (f"v {motor} 0", f"w {self._axis}.requested_state {AXIS_IDLE}")
            self._get_in_step(blind if wanted_axis == AXIS_IDLE else ())
            if wanted_axis == AXIS_IDLE:
                self._sent_state = None
        write_state = wanted_axis != self._sent_state
        if status or write_state or reset or self._status_due:
            # First, so that a garbled feedback line cannot hold a state change back.
            self._status_due = True  # until a status read succeeds: stale status is no status
            first = ("sc",) if reset else ()
            axis_state, error = self._read_status(wanted_axis if write_state else None, first, rejections)
            if (not write_state and axis_state != wanted_axis and not error
                    and self._request_taken()):
                # The axis left the wanted state on its own (an error that is cleared now, or
                # another master): ask again.
                axis_state, error = self._read_status(wanted_axis, (), rejections)
            self._status_due = False
        else:
            with self._lock:
                axis_state, error = self._published.axis_state, self._published.error
        feedback = parse_feedback(self._transact(f"f {motor}", f"v {motor} {velocity:.4f}", (), rejections))
        published = _Published(
            time.monotonic(), feedback.velocity * 60.0, feedback.position, axis_state, error
        )
        with self._lock:
            self._published = published
        velocity_refusal = next((r for r in rejections if r.command.startswith("v ")), None)
        running = AXIS_CLOSED_LOOP in (wanted_axis, axis_state)  # idle, "v" moves nothing
        if velocity_refusal is not None and running and not refused:
            self._idle_after_refused_velocity(velocity_refusal, rejections)
        if rejections:
            raise rejections[0]

    def _idle_after_refused_velocity(
        self, refusal: CommandRejectedError, rejections: list[CommandRejectedError]
    ) -> None:
        """The axis does not take velocity commands, so it cannot be stopped by one: idle it.

        The drive then reads FAULT (with the controller's reply) and stays idle until
        ``reset_fault()``, like a fault the controller reported itself.
        """
        fault = DriveFault(
            0, f"controller refused the velocity command ({refusal.reply}): axis idled",
            time.monotonic(), {"command": refusal.command, "reply": refusal.reply},
        )
        with self._lock:
            self._velocity_refused = fault
        self._read_status(AXIS_IDLE, (), rejections)

    def _read_status(
        self, write: int | None, first: tuple[str, ...], rejections: list[CommandRejectedError]
    ) -> tuple[int, int]:
        """Current state and error, writing requested_state ``write`` first unless None."""
        state_write = f"w {self._axis}.requested_state {write}" if write is not None else None
        refused = len(rejections)
        state_line = self._transact(f"r {self._axis}.current_state", state_write, first, rejections)
        if write is not None:
            with self._lock:
                self._counters["state_writes"] += 1
            self._sent_state = write if len(rejections) == refused else None
        state = parse_axis_state(state_line, f"{self._axis}.current_state")
        error = parse_axis_error(self._transact(f"r {self._axis}.error"), f"{self._axis}.error")
        return state, error

    def _request_taken(self) -> bool:
        """True when no state request is pending on the axis (requested_state reads 0)."""
        prop = f"{self._axis}.requested_state"
        return parse_axis_state(self._transact(f"r {prop}"), prop) == AXIS_UNDEFINED

    def _record(self, error: DriverError, kind: str) -> None:
        with self._lock:
            self._counters["errors"] += 1
            self._counters[kind] += 1
            self.last_error = error

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            if self._stop.is_set():
                return
            with self._io_lock:
                if self._port is None and not self._reopen():
                    continue
                with self._lock:
                    wanted = self._wanted_states[0] if self._wanted_states else self._wanted_in_force
                    rpm = self._pending_rpm
                    resets = self._resets_requested
                reset = resets > self._resets_sent
                status = self._exchanges % self.settings.status_every == 0
                started = time.monotonic()
                try:
                    self._exchange_once(wanted, rpm, reset, status)
                    self._sent(wanted, resets)
                    self._protocol_trouble.healthy()
                    self._link_trouble.healthy()
                    self._internal_trouble.healthy()
                except ProtocolError as error:
                    self._record(error, "protocol_errors")
                    if isinstance(error, CommandRejectedError):
                        self._protocol_trouble.occurred(str(error), "rejected")
                    else:
                        self._protocol_trouble.occurred(str(error), "garbled")
                    self._drain()
                except SerialLinkError as error:
                    self._lose_link(error)
                except Exception as error:  # a bug must not end the exchange thread
                    self._record(DriverError(f"{self.name}: exchange failed: {error!r}"), "internal_errors")
                    if not self._internal_trouble.episode.active:
                        logger.error("%s: exchange failed", self._who, exc_info=True)
                    self._internal_trouble.occurred(repr(error), "bug")
                    self._in_step = False
                duration = time.monotonic() - started
                with self._lock:
                    self._exchanges += 1
                    self._last_exchange_s = duration
                    self._max_exchange_s = max(self._max_exchange_s, duration)

    def _reopen(self) -> bool:
        """Reopen the port after a link loss; True when it is open and the firmware checked.

        Only a port that cannot be opened, or a refused firmware, backs off: a controller that
        hears but does not answer is told idle at zero on every try.
        """
        try:
            self._open_port()
            self._idle_and_check_firmware()
        except SerialLinkError as error:
            if self._port is None:  # the port did not open
                self._record(error, "link_errors")
                self._link_trouble.occurred(str(error), error.kind)
                self._back_off()
            else:
                self._lose_link(error)
            return False
        except FirmwareNotSupportedError as error:
            self._close_port()
            self._record(error, "link_errors")
            self._link_trouble.occurred(str(error), "firmware refused")
            self._back_off()
            return False
        except ProtocolError as error:
            self._close_port()
            self._record(error, "protocol_errors")
            self._protocol_trouble.occurred(str(error), "garbled")
            return False
        self._backoff_s = self.settings.reconnect_min_s
        with self._lock:
            self._counters["reopens"] += 1
            self._keep_latest_wanted_locked()
        logger.debug("%s: reopened", self._who)
        return True

    def _idle_and_check_firmware(self) -> None:
        """After a reopen: the controller may have restarted, or may hear without answering, so
        it is told idle at zero before anything else, and its firmware is checked again."""
        self._get_in_step((f"v {self.settings.motor} 0", f"w {self._axis}.requested_state {AXIS_IDLE}"))
        with self._lock:
            self._counters["state_writes"] += 1
        self.firmware = self._check_firmware()

    def _back_off(self) -> None:
        self._stop.wait(self._backoff_s)
        self._backoff_s = min(self._backoff_s * 2, self.settings.reconnect_max_s)

    def _lose_link(self, error: SerialLinkError) -> None:
        self._record(error, "link_errors")
        self._link_trouble.occurred(str(error), error.kind)
        self._close_port()
        with self._lock:
            # The controller may restart before the port is back: send idle first.
            self._link_losses += 1
            self._published = _Published()
            self._send_only_disabled_locked()

    def _sent(self, wanted: WantedState, resets: int) -> None:
        """An exchange carrying ``wanted`` (and resets up to ``resets``) succeeded."""
        with self._lock:
            if self._wanted_states and self._wanted_states[0] is wanted:
                self._wanted_in_force = self._wanted_states.popleft()
            self._resets_sent = max(self._resets_sent, resets)

    def _send_only_disabled_locked(self) -> None:
        """Unsent states and resets dropped: every exchange from now sends idle at zero."""
        self._pending_rpm = 0.0
        self._wanted_states.clear()
        if self._wanted_in_force is not WantedState.DISABLED:
            self._wanted_states.append(WantedState.DISABLED)
        self._resets_sent = self._resets_requested

    def _keep_latest_wanted_locked(self) -> None:
        # Replaying stale enables to a controller that comes back would be unsafe.
        if self._wanted_states:
            latest = self._wanted_states[-1]
            self._wanted_states.clear()
            if latest is not self._wanted_in_force:
                self._wanted_states.append(latest)

    def _drain(self) -> None:
        """Drop whatever is left of a garbled answer; the next exchange gets in step first."""
        self._in_step = False
        try:
            if self._port is not None:
                self._port.reset_input_buffer()
        except (serial.SerialException, OSError):
            self._close_port()

    # --- the tick --------------------------------------------------------------------

    def read(self) -> None:
        was_online = self._state is not DriveState.OFFLINE
        with self._lock:
            self._feedback = _Published(**vars(self._published))
            link_losses = self._link_losses
        feedback = self._feedback
        reason = f"no feedback for more than {self.settings.stale_after_s:g} s"
        if link_losses != self._link_losses_seen:
            # Even if it is back already: it went away since the last tick, maybe restarted.
            self._link_losses_seen = link_losses
            self._state = DriveState.OFFLINE
            reason = f"link down: {self.last_error}"
        elif self._thread is None or time.monotonic() - feedback.time > self.settings.stale_after_s:
            self._state = DriveState.OFFLINE
        elif feedback.error:
            self._state = DriveState.FAULT
            if self._fault is None or self._fault.code != feedback.error:
                self._fault = DriveFault(
                    feedback.error,
                    f"axis error {feedback.error:#x} ({describe_axis_error(feedback.error)})",
                    time.monotonic(),
                )
        elif self._velocity_refused is not None:
            self._state = DriveState.FAULT
            self._fault = self._velocity_refused
        elif feedback.axis_state == AXIS_CLOSED_LOOP:
            self._fault = None
            quick_stop = self._wanted is WantedState.QUICK_STOP
            self._state = DriveState.QUICK_STOP if quick_stop else DriveState.ENABLED
        else:
            self._fault = None
            self._state = DriveState.ENABLING if self._wanted is WantedState.ENABLED else DriveState.DISABLED
        if self._watch_for_loss(was_online, reason):
            with self._lock:
                self._send_only_disabled_locked()

    def write(self) -> None:
        wanted = self._wanted
        with self._lock:
            # Lost (as of read(), or since: the exchange thread closed the port meanwhile):
            # leave the reset pending and send nothing but idle at zero.
            if self._state is DriveState.OFFLINE or self._link_losses != self._link_losses_seen:
                self._send_only_disabled_locked()
            else:
                self._pending_rpm = self.velocity_command
                last = self._wanted_states[-1] if self._wanted_states else self._wanted_in_force
                if wanted is not last:
                    self._wanted_states.append(wanted)
                    if len(self._wanted_states) > 16:
                        self._keep_latest_wanted_locked()
                if self._take_reset_request():
                    self._resets_requested += 1
        self._wake.set()

    def quick_stop(self) -> None:
        """Hold closed loop at zero velocity: the controller brakes on its own velocity ramp."""
        super().quick_stop()

    # --- state -----------------------------------------------------------------------

    @property
    def state(self) -> DriveState:
        return self._state

    @property
    def actual_velocity(self) -> float:
        return self._feedback.velocity_rpm if self._state is not DriveState.OFFLINE else 0.0

    @property
    def position_turns(self) -> float:
        """Motor position in turns as of the last ``read()``."""
        return self._feedback.position_turns

    @property
    def fault(self) -> DriveFault | None:
        return self._fault

    def diagnostics(self) -> dict[str, Any]:
        with self._lock:
            counters = dict(self._counters)
            last_error = None if self.last_error is None else str(self.last_error)
            exchanges = self._exchanges
            last_exchange_s, max_exchange_s = self._last_exchange_s, self._max_exchange_s
            commands_pending = len(self._wanted_states) + (self._resets_requested > self._resets_sent)
        feedback = self._feedback
        fault = self._fault
        return {
            "summary": ["state", "fault", "axis_state", "last_error", "firmware", "port"],
            "name": self.name,
            "port": self.settings.port,
            "firmware": None if self.firmware is None else _version_text(self.firmware),
            "online": self._state is not DriveState.OFFLINE,
            "state": self._state.value,
            "fault": None if fault is None else {"value": fault.code, "text": fault.text},
            "axis_state": {
                "value": feedback.axis_state,
                "text": AXIS_STATE_NAMES.get(feedback.axis_state, f"state {feedback.axis_state}"),
            },
            "axis_error": {"value": feedback.error, "text": describe_axis_error(feedback.error)},
            "exchanges": exchanges,
            **counters,
            "last_error": last_error,
            "last_exchange_ms": round(last_exchange_s * 1000, 3),
            "max_exchange_ms": round(max_exchange_s * 1000, 3),
            "commands_pending": commands_pending,
        }


#: The tables of a cart's config these settings read, in the order the plugin guide shows them
#: (the cart chooses the table name: ``[traction]`` in ``serial_drive``).
KEY_TABLES = (("drive", SerialDriveSettings),)
