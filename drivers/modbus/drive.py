"""A velocity drive (VFD, BLDC controller) over Modbus TCP or RTU, described by a register map.

Each ``write()`` hands this tick's control word and setpoint to a background exchange (see
:mod:`drivers.modbus.link` for why) and each ``read()`` takes the latest feedback it published;
neither waits on the bus. Every distinct control word a ``write()`` hands over reaches the device,
in order, even when the exchange is busy for several ticks (see :class:`ControlWordQueue`), so no
fault-reset, enable or quick-stop edge is lost. When feedback is older than ``stale_after_s``,
or the link went down, the drive reads as OFFLINE and is lost: its commands are forgotten, every
exchange sends control word 0 and setpoint 0 until it is back, and it stays DISABLED until the
host calls ``enable()`` again (:class:`~drivers.base.CommandedDrive`). Exception responses to the cyclic exchange are counted and kept in
``last_error`` (a :class:`ModbusExceptionError` naming register and reason); the blocking
``read_register`` / ``write_register`` calls (for ``init()`` and tools) raise them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, ClassVar

from drivers.base import CommandedDrive, DriveFault, DriveNotFoundError, DriveState, WantedState
from drivers.config import Range, setting, settings_from_mapping
from drivers.modbus.link import ExchangeWorker, ModbusLink, ModbusLinkSettings
from drivers.modbus.registers import (
    DriveRegisterMap,
    ModbusError,
    ModbusExceptionError,
    ModbusLinkError,
    plan_reads,
)

logger = logging.getLogger("ladder.drivers.modbus")


@dataclass(frozen=True)
class ModbusDriveSettings:
    """A Modbus drive: its name, link and register map."""

    RANGES: ClassVar[dict[str, Range]] = {
        "stale_after_s": Range(0, minimum_exclusive=True), "close_timeout_s": Range(0, minimum_exclusive=True),
    }

    name: str = setting("modbus-drive", doc="its name in messages, logs and diagnostics")
    link: ModbusLinkSettings = setting(factory=ModbusLinkSettings, doc="how to reach it (`.link`, rows below)")
    registers: DriveRegisterMap = setting(factory=DriveRegisterMap, doc="where it keeps its values (`.registers`, rows below)")
    stale_after_s: float = setting(0.25, unit="s", doc="feedback older than this (or the link down): the drive reads OFFLINE and is lost, its commands forgotten, DISABLED until `enable()`")
    close_timeout_s: float = setting(0.5, unit="s", doc="how long `close()` waits for a running exchange to end before it writes control word 0 and setpoint 0 and disconnects")

    @classmethod
    def from_mapping(cls, mapping: Any, where: str = "modbus drive") -> ModbusDriveSettings:
        """Settings from a TOML table or dict; a clear :class:`ConfigError` on bad input."""
        return settings_from_mapping(cls, mapping, where)


class ControlWordQueue:
    """The control words ``write()`` handed over, each sent to the device at least once, in order.

    Consecutive equal words count as one. A word leaves the queue only once a write carrying it
    was answered, so a busy or failing exchange delays it but never drops it. One word goes out
    per exchange (one per tick at most), so the device sees each for a whole tick: a pulse
    shorter than the device's own scan could be missed.

    When the drive is lost, :meth:`forget` drops every unsent word: replaying stale enables to a
    drive that comes back would be unsafe. Beyond ``limit`` unsent words only the last word with
    ``keep_mask`` bits (the fault reset) and the latest word are kept (:meth:`collapse`).
    """

    def __init__(self, keep_mask: int, initial: int = 0, limit: int = 16) -> None:
        self._keep_mask = keep_mask
        self._limit = limit
        self._lock = threading.Lock()
        self._pending: deque[int] = deque()
        self._current = initial

    def hand_over(self, word: int) -> None:
        """Queue ``word`` unless it equals the word queued (or in force) last."""
        with self._lock:
            last = self._pending[-1] if self._pending else self._current
            if word == last:
                return
            self._pending.append(word)
            if len(self._pending) > self._limit:
                self._collapse_locked()

    def next_word(self) -> int:
        """The word the next exchange sends: the oldest unsent one, else the one in force."""
        with self._lock:
            return self._pending[0] if self._pending else self._current

    def sent(self, word: int) -> None:
        """Record that a write carrying ``word`` was answered by the device."""
        with self._lock:
            # An answer to a word taken before forget() must not bring that word back.
            if self._pending and self._pending[0] == word:
                self._current = self._pending.popleft()

    def forget(self, word: int = 0) -> None:
        """Drop every unsent word; from now on the exchanges send ``word`` (the drive was lost)."""
        with self._lock:
            self._pending.clear()
            self._current = word

    def collapse(self) -> None:
        """Keep only the last word with ``keep_mask`` bits and the latest word."""
        with self._lock:
            self._collapse_locked()

    def _collapse_locked(self) -> None:
        if not self._pending:
            return
        latest = self._pending[-1]
        kept = [word for word in self._pending if word & self._keep_mask][-1:]
        self._pending.clear()
        self._pending.extend(kept)
        if latest not in kept:
            self._pending.append(latest)

    @property
    def pending(self) -> int:
        """How many words wait to be sent."""
        with self._lock:
            return len(self._pending)


class StatusWordDrive(CommandedDrive):
    """What a Modbus drive run by a control word and read by a status word has in common: the
    velocity drive (:class:`ModbusDrive`) and the position servo
    (:class:`drivers.modbus.position.ModbusPositionDrive`).

    Each ``write()`` of a subclass hands this tick's words to a background exchange, which
    publishes what it read back (``_published``: ``time``, ``status``, ``fault_code`` and the
    drive's own values). Here: the tick's ``read()`` with its loss rules, the control word for the
    wanted state, the state from the status word and fault code (Safe Torque Off told apart by
    the map's ``sto_fault_code``), and register access by name. A subclass's ``__init__`` sets
    what these use (``settings``, ``registers``, ``_lock``, ``_link``, ``_worker``, ...) and it
    defines ``_send_only_disabled_locked()``.
    """

    _logger = logger

    def _send_only_disabled_locked(self) -> None:
        """Unsent words dropped: every exchange from now sends only what leaves the drive disabled."""
        raise NotImplementedError

    def read(self) -> None:
        was_online = self._state is not DriveState.OFFLINE
        with self._lock:
            link_losses, link_loss_error = self._link_losses, self._link_loss_error
        self._feedback = self._take_published()
        self._update_state()
        if link_losses != self._link_losses_seen:
            # Even if it is back already: it went away since the last tick, maybe restarted.
            self._link_losses_seen = link_losses
            self._state = DriveState.OFFLINE
            reason = f"link down: {link_loss_error}"
        else:
            reason = f"no feedback for more than {self.settings.stale_after_s:g} s"
        if self._watch_for_loss(was_online, reason):
            with self._lock:
                self._send_only_disabled_locked()

    def _control_word(self, wanted: WantedState, reset: bool) -> int:
        registers = self.registers
        word = 0
        if wanted is WantedState.ENABLED:
            word |= 1 << registers.control_enable_bit
        elif wanted is WantedState.QUICK_STOP:
            word |= (1 << registers.control_enable_bit) | (1 << registers.control_quick_stop_bit)
        if reset:
            word = 1 << registers.control_fault_reset_bit
        return word

    def _take_published(self) -> Any:
        with self._lock:
            return type(self._published)(**vars(self._published))

    def _update_state(self) -> None:
        feedback = self._feedback
        registers = self.registers
        if not self._opened or time.monotonic() - feedback.time > self.settings.stale_after_s:
            self._state = DriveState.OFFLINE
            return
        status = feedback.status
        if status & (1 << registers.status_fault_bit):
            self._state = DriveState.FAULT
            if self._fault is None or self._fault.code != feedback.fault_code:
                text = self._fault_texts.get(
                    feedback.fault_code, f"drive fault code {feedback.fault_code:#06x}"
                )
                detail: dict[str, object] = {}
                if feedback.fault_code == registers.sto_fault_code:
                    text = (f"{self.name}: STO active: drive cannot enable (its Safe Torque Off input is open; "
                            f"fault code {feedback.fault_code:#06x})")
                    detail["sto"] = True
                self._fault = DriveFault(feedback.fault_code, text, time.monotonic(), detail=detail)
                logger.warning("%s: fault %s: %s", self.name, feedback.fault_code, text)
            return
        self._fault = None
        if status & (1 << registers.status_quick_stop_bit):
            self._state = DriveState.QUICK_STOP
        elif status & (1 << registers.status_enabled_bit):
            self._state = DriveState.ENABLED
        elif self._wanted is WantedState.ENABLED:
            self._state = DriveState.ENABLING
        else:
            self._state = DriveState.DISABLED

    def read_register(self, name: str) -> float:
        """Read a mapped register by name now; raises the typed errors."""
        spec = self._named.get(name)
        if spec is None:
            raise KeyError(f"{self.name}: no register {name!r} (known: {', '.join(self._named)})")
        return self._link.read(name, spec)

    @property
    def state(self) -> DriveState:
        return self._state

    @property
    def fault(self) -> DriveFault | None:
        return self._fault

    @property
    def last_error(self) -> Exception | None:
        """The last error of the background exchange (typed), or None."""
        return self._worker.last_error


@dataclass
class _Feedback:
    time: float = 0.0
    actual_rpm: float = 0.0
    status: int = 0
    fault_code: int = 0


class ModbusDrive(StatusWordDrive):
    """A drive whose control word, setpoint, actual speed and status live in Modbus registers."""

    def __init__(self, settings: ModbusDriveSettings) -> None:
        super().__init__()
        self.settings = settings
        self.name = settings.name
        self.registers = settings.registers
        self._named = self.registers.named_registers()
        self._fault_texts = self.registers.fault_text_by_code()
        self._read_plan = plan_reads(self._named, ("actual", "status", "fault_code"))
        self._control_words = ControlWordQueue(
            keep_mask=1 << self.registers.control_fault_reset_bit, initial=0
        )
        self._link = ModbusLink(self.name, settings.link)
        self._worker = ExchangeWorker(
            self._link, self._exchange, self._link_down, self._control_words.collapse
        )
        self._lock = threading.Lock()
        self._pending_setpoint = 0.0
        self._link_losses = 0  # counted by the exchange thread, under _lock
        self._link_losses_seen = 0  # as of the last read()
        self._link_loss_error = ""  # the error that took the link down last
        self._published = _Feedback()
        self._feedback = _Feedback()
        self._state = DriveState.OFFLINE
        self._fault: DriveFault | None = None
        self._opened = False

    # --- lifecycle -----------------------------------------------------------------------

    def open(self) -> None:
        """Connect, check every mapped register answers, and start the background exchange.

        Raises :class:`DriveNotFoundError` when the device cannot be reached and
        :class:`ModbusExceptionError` when a mapped register is refused.
        """
        try:
            self._link.connect()
        except ModbusLinkError as error:
            raise DriveNotFoundError(str(error)) from error
        try:
            for span in plan_reads(self._named, self._named):
                self._link.read_span(span)
            self._exchange_once(control=0, setpoint=0.0)
        except ModbusLinkError as error:
            self._link.close()
            raise DriveNotFoundError(str(error)) from error
        except ModbusError:
            self._link.close()
            raise
        self._opened = True
        self._worker.start()
        self._feedback = self._take_published()
        self._update_state()

    def close(self) -> None:
        """Command zero speed and power off (bounded by ``close_timeout_s``), then disconnect."""
        self._forget_commands()
        stopped = self._worker.stop(self.settings.close_timeout_s)
        if not stopped:
            logger.warning("%s: exchange thread still busy at close", self.name)
        if self._link.connected:
            try:
                self._exchange_once(control=0, setpoint=0.0, feedback=False)
            except ModbusError as error:
                logger.warning("%s: could not leave the drive disabled: %s", self.name, error)
        self._link.close()
        self._opened = False
        self._state = DriveState.OFFLINE

    # --- the tick ------------------------------------------------------------------------

    def write(self) -> None:
        with self._lock:
            # Lost (as of read(), or since: the exchange thread saw the link go down meanwhile):
            # leave the reset pending and send nothing but disabled, zero.
            lost = self._state is DriveState.OFFLINE or self._link_losses != self._link_losses_seen
            if lost:
                self._send_only_disabled_locked()
            else:
                # A reset word is handed over once; the next tick's word clears the bit (an edge).
                word = self._control_word(self._wanted, self._take_reset_request())
                self._pending_setpoint = self.velocity_command
                # Under _lock, so a link loss in the exchange thread cannot slip in between.
                self._control_words.hand_over(word)
        self._worker.wake()

    def _send_only_disabled_locked(self) -> None:
        """Unsent words dropped: every exchange from now sends control word 0 and setpoint 0."""
        self._pending_setpoint = 0.0
        self._control_words.forget(0)

    # --- background exchange -------------------------------------------------------------

    def _exchange(self) -> None:
        control = self._control_words.next_word()
        with self._lock:
            setpoint = self._pending_setpoint
        self._write_commands(control, setpoint)
        self._control_words.sent(control)
        self._read_feedback()

    def _exchange_once(self, control: int, setpoint: float, feedback: bool = True) -> None:
        self._write_commands(control, setpoint)
        if feedback:
            self._read_feedback()

    def _write_commands(self, control: int, setpoint: float) -> None:
        registers = self.registers
        control_words = registers.control.encode_raw(control)
        setpoint_words = registers.setpoint.encode(setpoint)
        if registers.setpoint.address == registers.control.address + registers.control.count:
            self._link.write_words(
                "control+setpoint", registers.control.address, control_words + setpoint_words
            )
        else:
            self._link.write_words("setpoint", registers.setpoint.address, setpoint_words)
            self._link.write_words("control", registers.control.address, control_words)

    def _read_feedback(self) -> None:
        values: dict[str, float] = {}
        for span in self._read_plan:
            words = self._link.read_span(span)
            for name in span.names:
                spec = self._named[name]
                start = spec.address - span.address
                values[name] = spec.decode(words[start : start + spec.count])
        published = _Feedback(
            time=time.monotonic(),
            actual_rpm=values["actual"],
            status=int(values["status"]),
            fault_code=int(values["fault_code"]),
        )
        with self._lock:
            self._published = published

    def _link_down(self) -> None:
        # The device may restart before the link is back: the first exchange then must not
        # carry the enable word (or setpoint) in force before the loss.
        with self._lock:
            self._link_losses += 1
            self._link_loss_error = str(self._worker.last_error)
            self._published = _Feedback()
            self._send_only_disabled_locked()
        logger.debug("%s: link down, sending disabled at zero once it is back", self.name)

    # --- blocking parameter access (init(), tools; not for the tick) ---------------------

    def write_register(self, name: str, value: float) -> None:
        """Write a mapped register by name now; raises the typed errors."""
        spec = self._named.get(name)
        if spec is None:
            raise KeyError(f"{self.name}: no register {name!r} (known: {', '.join(self._named)})")
        self._link.write_words(name, spec.address, spec.encode(value))

    # --- state ---------------------------------------------------------------------------

    @property
    def actual_velocity(self) -> float:
        return self._feedback.actual_rpm if self._state is not DriveState.OFFLINE else 0.0

    def diagnostics(self) -> dict[str, Any]:
        """Link health and counters, with the status and fault decoded for people.

        ``status_word`` and ``fault`` are ``{"value": raw, "text": meaning}``; ``summary`` names
        the keys a dashboard shows first.
        """
        age = time.monotonic() - self._feedback.time if self._feedback.time else None
        feedback = self._feedback
        fault = self._fault
        return {
            "summary": ["state", "fault", "status_word", "last_error", "last_error_age_s", "link"],
            "name": self.name,
            "link": self.settings.link.describe(),
            "online": self._state is not DriveState.OFFLINE,
            "state": self._state.value,
            "fault": None if fault is None else {"value": fault.code, "text": f"{fault.code:#06x} {fault.text}"},
            "status_word": {"value": feedback.status, "text": self._describe_status(feedback.status)},
            "feedback_age_ms": None if age is None else round(age * 1000, 1),
            "commands_pending": self._control_words.pending,
            **self._worker.snapshot(),
        }

    def _describe_status(self, status: int) -> str:
        registers = self.registers
        flags = [name for name, bit in (
            ("enabled", registers.status_enabled_bit),
            ("quick stop", registers.status_quick_stop_bit),
            ("fault", registers.status_fault_bit),
        ) if status & (1 << bit)]
        return ", ".join(flags) or "disabled"


__all__ = ["ControlWordQueue", "ModbusDrive", "ModbusDriveSettings", "ModbusExceptionError", "StatusWordDrive"]
