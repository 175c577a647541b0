"""A velocity drive speaking the ODrive-style ASCII protocol (:mod:`drivers.serial.protocol`) over pyserial.

As with the Modbus drive, ``write()`` hands the commands to a background exchange and wakes it;
``read()`` takes what it last published. One exchange is up to four short lines at the port's
baud rate (at 115200 baud ~0.1 ms per byte, each answer ~2 ms round trip on a pty), too long
to do inside a 20 ms tick without eating a large share of it, and a silent controller would
cost a timeout every tick. A garbage or partial line is a :class:`ProtocolError`, counted and
kept as ``last_error``; a vanished port (its device gone, or read errors) is closed and
reopened in the background with backoff.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import serial

from drivers.base import Drive, DriveFault, DriveNotFoundError, DriveState, DriverError, WantedState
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
        if self.timeout_s <= 0 or self.stale_after_s <= 0:
            raise ValueError("timeout_s and stale_after_s must be positive")
        if not 0 < self.reconnect_min_s <= self.reconnect_max_s:
            raise ValueError("reconnect_min_s must be positive and <= reconnect_max_s")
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


class SerialDrive(Drive):
    """One axis of an ODrive-style controller on a serial port."""

    def __init__(self, settings: SerialDriveSettings) -> None:
        self.settings = settings
        self.name = settings.name
        self._axis = f"axis{settings.motor}"
        self._port: serial.Serial | None = None
        self._io_lock = threading.Lock()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wanted = WantedState.DISABLED
        self._velocity_rpm = 0.0
        self._reset_requested = False
        self._pending: tuple[WantedState, float, bool] = (WantedState.DISABLED, 0.0, False)
        self._published = _Published()
        self._feedback = _Published()
        self._state = DriveState.OFFLINE
        self._fault: DriveFault | None = None
        self._exchanges = 0
        self._counters = {"errors": 0, "protocol_errors": 0, "link_errors": 0, "reopens": 0}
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
        self._wanted = WantedState.DISABLED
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
        wanted_axis = AXIS_CLOSED_LOOP if wanted is WantedState.ENABLED else AXIS_IDLE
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
                    self._counters["reopens"] += 1
                    logger.info("%s: reopened %s", self.name, self.settings.port)
                with self._lock:
                    wanted, rpm, reset = self._pending
                status = self._exchanges % self.settings.status_every == 0
                try:
                    self._exchange_once(wanted, rpm, reset, status)
                    if reset:
                        with self._lock:
                            self._pending = (*self._pending[:2], False)
                except ProtocolError as error:
                    self._record(error, "protocol_errors")
                    logger.warning("%s: %s", self.name, error)
                    self._drain()
                except SerialLinkError as error:
                    self._record(error, "link_errors")
                    logger.warning("%s: %s", self.name, error)
                    self._close_port()
                except Exception as error:  # a bug must not end the exchange thread
                    self._record(DriverError(str(error)), "errors")
                    logger.exception("%s: exchange failed", self.name)
                self._exchanges += 1

    def _drain(self) -> None:
        """Drop whatever is left of a garbled answer so the next exchange starts in step."""
        try:
            if self._port is not None:
                self._port.reset_input_buffer()
        except (serial.SerialException, OSError):
            self._close_port()

    # --- the tick --------------------------------------------------------------------

    def read(self) -> None:
        with self._lock:
            self._feedback = _Published(**vars(self._published))
        feedback = self._feedback
        if self._thread is None or time.monotonic() - feedback.time > self.settings.stale_after_s:
            self._state = DriveState.OFFLINE
        elif feedback.error:
            self._state = DriveState.FAULT
            if self._fault is None or self._fault.code != feedback.error:
                self._fault = DriveFault(feedback.error, f"axis error {feedback.error:#x}", time.monotonic())
        elif feedback.axis_state == AXIS_CLOSED_LOOP:
            self._fault = None
            self._state = DriveState.ENABLED
        else:
            self._fault = None
            self._state = DriveState.ENABLING if self._wanted is WantedState.ENABLED else DriveState.DISABLED

    def write(self) -> None:
        with self._lock:
            reset = self._reset_requested or self._pending[2]
            self._pending = (self._wanted, self._velocity_rpm, reset)
        self._reset_requested = False
        self._wake.set()

    # --- commands --------------------------------------------------------------------

    def set_velocity(self, rpm: float) -> None:
        self._velocity_rpm = float(rpm)

    def enable(self) -> None:
        self._wanted = WantedState.ENABLED

    def disable(self) -> None:
        self._wanted = WantedState.DISABLED

    def quick_stop(self) -> None:
        """This protocol has no quick stop of its own: command zero and idle the axis."""
        self._wanted = WantedState.QUICK_STOP

    def reset_fault(self) -> None:
        self._reset_requested = True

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
        return {
            "name": self.name,
            "port": self.settings.port,
            "online": self._state is not DriveState.OFFLINE,
            "state": self._state.value,
            "exchanges": self._exchanges,
            **counters,
            "last_error": last_error,
        }
