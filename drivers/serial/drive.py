"""A velocity drive speaking the ODrive-style ASCII protocol (:mod:`drivers.serial.protocol`) over pyserial.

As with the Modbus drive, ``write()`` hands the commands to a background exchange and wakes it;
``read()`` takes what it last published. One exchange is up to four short lines at the port's
baud rate (at 115200 baud ~0.1 ms per byte, each answer ~2 ms round trip on a pty), too long
to do inside a 20 ms tick without eating a large share of it, and a silent controller would
cost a timeout every tick. A garbage or partial line is a :class:`ProtocolError`, counted and
kept as ``last_error``; a vanished port (its device gone, or read errors) is closed and
reopened in the background with backoff.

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
from typing import Any

import serial

from drivers.base import CommandedDrive, DriveFault, DriveNotFoundError, DriverError, DriveState, WantedState
from drivers.config import settings_from_mapping
from drivers.serial.protocol import (
    AXIS_CLOSED_LOOP,
    AXIS_IDLE,
    ProtocolError,
    encode_line,
    parse_feedback,
    parse_value,
)

logger = logging.getLogger("ladder.drivers.serial")


class SerialLinkError(DriverError):
    """The serial port is gone, cannot be opened, or the controller did not answer in time."""


@dataclass(frozen=True)
class SerialDriveSettings:
    """A serial drive: its port, axis and timing."""

    port: str
    name: str = "serial-drive"
    motor: int = 0
    baudrate: int = 115200
    checksum: bool = True
    timeout_s: float = 0.05
    stale_after_s: float = 0.25
    reconnect_min_s: float = 0.05
    reconnect_max_s: float = 2.0
    status_every: int = 5  # read state and error every N exchanges

    def validate(self) -> None:
        if self.motor not in (0, 1):
            raise ValueError(f"motor: must be 0 or 1, got {self.motor}")
        if self.baudrate <= 0:
            raise ValueError(f"baudrate: must be positive, got {self.baudrate}")
        for name in ("timeout_s", "stale_after_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")
        if not 0 < self.reconnect_min_s <= self.reconnect_max_s:
            raise ValueError(
                f"reconnect_min_s: must be positive and <= reconnect_max_s, got "
                f"{self.reconnect_min_s} and {self.reconnect_max_s}"
            )
        if self.status_every < 1:
            raise ValueError(f"status_every: must be >= 1, got {self.status_every}")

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


class SerialDrive(CommandedDrive):
    """One axis of an ODrive-style controller on a serial port."""

    _logger = logger

    def __init__(self, settings: SerialDriveSettings) -> None:
        super().__init__()
        self.settings = settings
        self.name = settings.name
        self._axis = f"axis{settings.motor}"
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
        }
        self._last_exchange_s = 0.0
        self._max_exchange_s = 0.0
        self.last_error: DriverError | None = None
        self._backoff_s = settings.reconnect_min_s
        self._sent_state: int | None = None

    # --- port ------------------------------------------------------------------------

    def _open_port(self) -> None:
        try:
            port = serial.Serial(
                self.settings.port, self.settings.baudrate, timeout=self.settings.timeout_s,
                write_timeout=self.settings.timeout_s,
            )
        except (serial.SerialException, OSError, ValueError) as error:
            raise SerialLinkError(f"{self.name}: cannot open {self.settings.port}: {error}") from error
        port.reset_input_buffer()
        self._port = port
        self._sent_state = None

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def _send(self, text: str) -> None:
        assert self._port is not None
        try:
            self._port.write(encode_line(text, self.settings.checksum))
        except (serial.SerialException, OSError) as error:
            raise SerialLinkError(f"{self.name}: write to {self.settings.port} failed: {error}") from error

    def _ask(self, text: str) -> bytes:
        assert self._port is not None
        self._send(text)
        try:
            line = self._port.readline()
        except (serial.SerialException, OSError) as error:
            raise SerialLinkError(f"{self.name}: read from {self.settings.port} failed: {error}") from error
        if not line:
            raise SerialLinkError(f"{self.name}: no answer to {text!r} within {self.settings.timeout_s} s")
        if not line.endswith(b"\n"):
            raise ProtocolError(f"{self.name}: partial line {line[:40]!r} in answer to {text!r}")
        return line

    # --- lifecycle -------------------------------------------------------------------

    def open(self) -> None:
        """Open the port, check the controller answers, start the background exchange."""
        try:
            with self._io_lock:
                self._open_port()
                self._exchange_once(WantedState.DISABLED, 0.0, False, status=True)
        except DriverError as error:
            with self._io_lock:
                self._close_port()
            raise DriveNotFoundError(f"{self.name}: no controller on {self.settings.port}: {error}") from error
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
                    self._send(f"v {self.settings.motor} 0")
                    self._send(f"w {self._axis}.requested_state {AXIS_IDLE}")
                except DriverError as error:
                    logger.warning("%s: could not idle the axis: %s", self.name, error)
            self._close_port()
        self._state = DriveState.OFFLINE

    # --- background exchange ---------------------------------------------------------

    def _exchange_once(self, wanted: WantedState, rpm: float, reset: bool, status: bool) -> None:
        motor = self.settings.motor
        if reset:
            self._send("sc")
            self._sent_state = None  # the axis went idle on its error: ask for the state again
        wanted_axis = AXIS_IDLE if wanted is WantedState.DISABLED else AXIS_CLOSED_LOOP
        velocity = rpm / 60.0 if wanted is WantedState.ENABLED else 0.0
        if wanted_axis != self._sent_state or status:
            self._send(f"w {self._axis}.requested_state {wanted_axis}")
            self._sent_state = wanted_axis
        self._send(f"v {motor} {velocity:.4f}")
        feedback = parse_feedback(self._ask(f"f {motor}"))
        published = _Published(time.monotonic(), feedback.velocity * 60.0, feedback.position)
        if status:
            published.axis_state = int(parse_value(self._ask(f"r {self._axis}.current_state"), "current_state"))
            published.error = int(parse_value(self._ask(f"r {self._axis}.error"), "error"))
        else:
            with self._lock:
                published.axis_state = self._published.axis_state
                published.error = self._published.error
        with self._lock:
            self._published = published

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
                if self._port is None:
                    try:
                        self._open_port()
                    except SerialLinkError as error:
                        self._record(error, "link_errors")
                        self._stop.wait(self._backoff_s)
                        self._backoff_s = min(self._backoff_s * 2, self.settings.reconnect_max_s)
                        continue
                    self._backoff_s = self.settings.reconnect_min_s
                    with self._lock:
                        self._counters["reopens"] += 1
                        self._keep_latest_wanted_locked()
                    logger.info("%s: reopened %s", self.name, self.settings.port)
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
                except ProtocolError as error:
                    self._record(error, "protocol_errors")
                    logger.warning("%s: %s", self.name, error)
                    self._drain()
                except SerialLinkError as error:
                    self._record(error, "link_errors")
                    logger.warning("%s: %s", self.name, error)
                    self._close_port()
                    with self._lock:
                        # The controller may restart before the port is back: send idle first.
                        self._link_losses += 1
                        self._published = _Published()
                        self._send_only_disabled_locked()
                except Exception as error:  # a bug must not end the exchange thread
                    self._record(DriverError(f"{self.name}: exchange failed: {error!r}"), "internal_errors")
                    logger.exception("%s: exchange failed", self.name)
                duration = time.monotonic() - started
                with self._lock:
                    self._exchanges += 1
                    self._last_exchange_s = duration
                    self._max_exchange_s = max(self._max_exchange_s, duration)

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
        """Drop whatever is left of a garbled answer so the next exchange starts in step."""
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
                self._fault = DriveFault(feedback.error, f"axis error {feedback.error:#x}", time.monotonic())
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
        return {
            "name": self.name,
            "port": self.settings.port,
            "online": self._state is not DriveState.OFFLINE,
            "state": self._state.value,
            "exchanges": exchanges,
            **counters,
            "last_error": last_error,
            "last_exchange_ms": round(last_exchange_s * 1000, 3),
            "max_exchange_ms": round(max_exchange_s * 1000, 3),
            "commands_pending": commands_pending,
        }
