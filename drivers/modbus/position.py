"""A position servo (steering axis, lift, turntable) over Modbus TCP or RTU, described by a register map.

The same shape as the velocity drive (:mod:`drivers.modbus.drive`): each ``write()`` hands this
tick's control word, target position and profile to a background exchange, each ``read()`` takes
the latest feedback it published, and neither waits on the bus. Control words reach the device
in order (:class:`~drivers.modbus.drive.ControlWordQueue`), so no enable, quick-stop or fault-reset
edge is lost. The rules are the velocity drive's:

- feedback older than ``stale_after_s``, or the link down, reads OFFLINE: the drive is lost, its
  commands (target position included) are forgotten, every exchange sends control word 0 and no
  target until it is back, and it stays DISABLED until the host calls ``enable()`` again;
- while lost, every value the device feeds (``actual_position``, ``in_position``, the limit
  switches, ...) reads ``None``: unknown, never the last value seen nor zero;
- while the drive is not wanted enabled, the target written is its own actual position, so it
  holds where it stands and an ``enable()`` never jumps to an old target; an ``enable()`` without
  a new target holds the position it had then.

Positions are the drive's counts (``set_target_position``, ``actual_position``); the ``units``
table gives them in degrees, radians or metres (``set_target_position_deg``,
``actual_position_rad``, ... from :class:`drivers.units.ScaledMotion`, the CiA 402 drive's own).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, ClassVar

from drivers.base import (
    DriveFault,
    DriveNotFoundError,
    DriveState,
    OperatingMode,
    WantedState,
    WrongModeError,
)
from drivers.config import Range, setting, settings_from_mapping
from drivers.modbus.drive import ControlWordQueue, StatusWordDrive
from drivers.modbus.link import ExchangeWorker, ModbusLink, ModbusLinkSettings
from drivers.modbus.registers import (
    ModbusError,
    ModbusLinkError,
    RegisterSpec,
    ServoRegisterMap,
    plan_reads,
)
from drivers.units import DriveUnits, ScaledMotion, UnitsError, finite_number

logger = logging.getLogger("ladder.drivers.modbus")


@dataclass(frozen=True)
class ModbusPositionDriveSettings:
    """A Modbus position servo: its name, link, register map, units and motion profile."""

    RANGES: ClassVar[dict[str, Range]] = {
        "stale_after_s": Range(0, minimum_exclusive=True), "close_timeout_s": Range(0, minimum_exclusive=True),
        "profile_velocity": Range(0, minimum_exclusive=True), "profile_acceleration": Range(0, minimum_exclusive=True),
    }

    name: str = setting("modbus-servo", doc="its name in messages, logs and diagnostics")
    link: ModbusLinkSettings = setting(factory=ModbusLinkSettings, doc="how to reach it (`.link`, rows below)")
    registers: ServoRegisterMap = setting(factory=ServoRegisterMap, doc="where it keeps its values (`.registers`, rows below)")
    units: DriveUnits = setting(factory=DriveUnits, doc="how its counts relate to the output's angle or travel (`.units`, rows below)")
    profile_velocity: float | None = setting(None, unit="counts/s", doc="the profile velocity written at `open()` where the map has the register; absent: the drive keeps its own")
    profile_acceleration: float | None = setting(None, unit="counts/s²", doc="the profile acceleration written at `open()` where the map has the register; absent: the drive keeps its own")
    stale_after_s: float = setting(0.25, unit="s", doc="feedback older than this (or the link down): the drive reads OFFLINE and is lost, its commands forgotten, DISABLED until `enable()`")
    close_timeout_s: float = setting(0.5, unit="s", doc="how long `close()` waits for a running exchange to end before it writes control word 0 and disconnects")

    def validate(self) -> None:
        for key, register in (("profile_velocity", "profile_velocity"), ("profile_acceleration", "profile_acceleration")):
            if getattr(self, key) is not None and getattr(self.registers, register) is None:
                raise _key_error(key, f"given, but registers.{register} is absent: the drive has nowhere to take it")

    @classmethod
    def from_mapping(cls, mapping: Any, where: str = "modbus servo") -> ModbusPositionDriveSettings:
        """Settings from a TOML table or dict; a clear :class:`ConfigError` on bad input."""
        return settings_from_mapping(cls, mapping, where)


def _key_error(key: str, message: str) -> ValueError:
    error = ValueError(message)
    error.key = key  # type: ignore[attr-defined]  # named in the ConfigError
    return error


@dataclass
class _Feedback:
    time: float = 0.0
    position: float = 0.0
    status: int = 0
    fault_code: int = 0
    velocity: float | None = None
    generation: int = -1  # the target generation written before this feedback was read


class ModbusPositionDrive(ScaledMotion, StatusWordDrive):
    """A position servo whose control word, target, actual position and status live in Modbus registers."""

    mode = OperatingMode.POSITION

    def __init__(self, settings: ModbusPositionDriveSettings) -> None:
        super().__init__()
        self.settings = settings
        self.name = settings.name
        self._who = f"drive {settings.name!r}"
        self._use_units(settings.units)
        self.registers = settings.registers
        self._named = self.registers.named_registers()
        self._fault_texts = self.registers.fault_text_by_code()
        feedback_names = ["actual_position", "status", "fault_code"]
        if self.registers.actual_velocity is not None:
            feedback_names.append("actual_velocity")
        self._read_plan = plan_reads(self._named, feedback_names)
        self._control_words = ControlWordQueue(keep_mask=1 << self.registers.control_fault_reset_bit, initial=0)
        self._link = ModbusLink(self.name, settings.link)
        self._worker = ExchangeWorker(self._link, self._exchange, self._link_down, self._control_words.collapse)
        self._lock = threading.Lock()
        self._target_command: int | None = None  # counts; None: hold where it stands
        self._target_generation = 0  # counts each new target handed over
        self._pending_target: int | None = None  # what the next exchange writes; None: no target
        self._pending_generation = 0
        self._profile = (settings.profile_velocity, settings.profile_acceleration)
        self._profile_written: tuple[float | None, float | None] = (None, None)
        self._link_losses = 0
        self._link_losses_seen = 0
        self._link_loss_error = ""
        self._published = _Feedback()
        self._feedback = _Feedback()
        self._state = DriveState.OFFLINE
        self._fault: DriveFault | None = None
        self._opened = False

    # --- lifecycle -----------------------------------------------------------------------

    def open(self) -> None:
        """Connect, check every mapped register answers, write the profile, start the exchange.

        Raises :class:`DriveNotFoundError` when the device cannot be reached and
        :class:`~drivers.modbus.registers.ModbusExceptionError` when a mapped register is refused.
        """
        try:
            self._link.connect()
        except ModbusLinkError as error:
            raise DriveNotFoundError(str(error)) from error
        try:
            for span in plan_reads(self._named, self._named):
                self._link.read_span(span)
            self._write_commands(0, None, -1)
            self._read_feedback()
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
        """Disable (control word 0, bounded by ``close_timeout_s``), then disconnect."""
        self._forget_commands()
        if not self._worker.stop(self.settings.close_timeout_s):
            logger.warning("%s: exchange thread still busy at close", self.name)
        if self._link.connected:
            try:
                self._link.write_words("control", self.registers.control.address,
                                       self.registers.control.encode_raw(0))
            except ModbusError as error:
                logger.warning("%s: could not leave the drive disabled: %s", self.name, error)
        self._link.close()
        self._opened = False
        self._state = DriveState.OFFLINE

    # --- commands ------------------------------------------------------------------------

    def set_velocity(self, rpm: float) -> None:
        """Refused: a position servo follows a target position (:meth:`set_target_position`)."""
        raise WrongModeError(f"{self._who}: set_velocity() on a position servo: give set_target_position() "
                             "(or its _deg / _rad / _m forms)")

    def set_target_position(self, counts: int) -> None:
        """The position to go to, in the drive's counts; followed while enabled (sent by ``write()``)."""
        if isinstance(counts, bool) or not isinstance(counts, int):
            value = finite_number(counts, self._who, "target position")
            if not float(value).is_integer():
                raise ValueError(f"{self._who}: target position in counts must be a whole number, got {counts!r}")
            counts = int(value)
        low, high = self.registers.target.raw_range()
        scale = self.registers.target.scale
        if not min(low * scale, high * scale) <= counts <= max(low * scale, high * scale):
            raise ValueError(f"{self._who}: target position {counts} counts is outside what "
                             f"registers.target holds ({low * scale:g} .. {high * scale:g})")
        with self._lock:
            if counts != self._target_command:
                self._target_generation += 1
            self._target_command = counts

    def set_profile(self, velocity: float, acceleration: float) -> None:
        """Profile velocity (counts/s) and acceleration (counts/s²), written by the next exchanges."""
        for register, value in (("profile_velocity", velocity), ("profile_acceleration", acceleration)):
            if getattr(self.registers, register) is None:
                raise WrongModeError(f"{self._who}: set_profile() needs registers.{register} in the map")
            finite_number(value, self._who, register.replace("_", " "))
            if value <= 0:
                raise ValueError(f"{self._who}: {register.replace('_', ' ')} must be positive, got {value!r}")
        self._profile = (float(velocity), float(acceleration))

    def set_profile_rad(self, radians_per_second: float, radians_per_second_squared: float) -> None:
        """:meth:`set_profile` with the output's rad/s and rad/s² (``units``)."""
        per_count = self._radians_per_count_needed("set_profile_rad()")
        self.set_profile(abs(finite_number(radians_per_second, self._who, "profile velocity") / per_count),
                         abs(finite_number(radians_per_second_squared, self._who, "profile acceleration") / per_count))

    @property
    def target_position(self) -> int | None:
        """The target in counts the host gave (None: none since it was enabled or lost)."""
        return self._target_command

    @property
    def profile(self) -> tuple[float | None, float | None]:
        """The profile velocity (counts/s) and acceleration (counts/s²) in force, None where the drive keeps its own."""
        return self._profile

    def _forget_commands(self) -> None:
        super()._forget_commands()
        with self._lock:
            self._target_command = None
            self._target_generation += 1

    # --- the tick ------------------------------------------------------------------------

    def write(self) -> None:
        with self._lock:
            lost = self._state is DriveState.OFFLINE or self._link_losses != self._link_losses_seen
            if lost:
                self._send_only_disabled_locked()
            else:
                word = self._control_word(self._wanted, self._take_reset_request())
                actual = round(self._feedback.position)
                if self._wanted is WantedState.ENABLED:
                    if self._target_command is None:  # enabled without a target: hold here
                        self._target_command = actual
                        self._target_generation += 1
                    self._pending_target = self._target_command
                else:
                    self._pending_target = actual  # disabled or stopping: hold where it stands
                self._pending_generation = self._target_generation
                self._control_words.hand_over(word)
        self._worker.wake()

    def _send_only_disabled_locked(self) -> None:
        self._pending_target = None
        self._control_words.forget(0)

    def _bit(self, bit: int | None) -> bool | None:
        if bit is None:
            return None
        return bool(self._feedback.status & (1 << bit))

    # --- background exchange -------------------------------------------------------------

    def _exchange(self) -> None:
        control = self._control_words.next_word()
        with self._lock:
            target, generation = self._pending_target, self._pending_generation
        self._write_commands(control, target, generation)
        self._control_words.sent(control)
        self._read_feedback(generation if target is not None else -1)

    def _write_commands(self, control: int, target: int | None, generation: int) -> None:
        """One write per run of adjacent registers: profile (when changed), target, control."""
        registers = self.registers
        writes: list[tuple[str, RegisterSpec, list[int]]] = []
        profile = self._profile
        if profile != self._profile_written:
            for value, name in zip(profile, ("profile_velocity", "profile_acceleration")):
                spec = getattr(registers, name)
                if value is not None and spec is not None:
                    writes.append((name, spec, spec.encode(value)))
        if target is not None:
            writes.append(("target", registers.target, registers.target.encode(target)))
        writes.append(("control", registers.control, registers.control.encode_raw(control)))
        for names, address, words in _merged(writes):
            self._link.write_words(names, address, words)
        self._profile_written = profile

    def _read_feedback(self, generation: int = -1) -> None:
        values: dict[str, float] = {}
        for span in self._read_plan:
            words = self._link.read_span(span)
            for name in span.names:
                spec = self._named[name]
                start = spec.address - span.address
                values[name] = spec.decode(words[start : start + spec.count])
        published = _Feedback(
            time=time.monotonic(),
            position=values["actual_position"],
            status=int(values["status"]),
            fault_code=int(values["fault_code"]),
            velocity=values.get("actual_velocity"),
            generation=generation,
        )
        with self._lock:
            self._published = published

    def _link_down(self) -> None:
        with self._lock:
            self._link_losses += 1
            self._link_loss_error = str(self._worker.last_error)
            self._published = _Feedback()
            self._profile_written = (None, None)  # a restarted drive has its own again
            self._send_only_disabled_locked()
        logger.debug("%s: link down, sending disabled once it is back", self.name)

    # --- state ---------------------------------------------------------------------------

    @property
    def online(self) -> bool:
        """False while the drive is lost: every value it feeds reads None then."""
        return self._state is not DriveState.OFFLINE

    @property
    def actual_position(self) -> int | None:  # type: ignore[override]
        """The actual position in counts as of the last ``read()``; None while lost (unknown)."""
        return round(self._feedback.position) if self.online else None

    @property
    def actual_position_rad(self) -> float | None:  # type: ignore[override]
        """``actual_position`` as the output's angle in radians; None while lost."""
        per_count = self._radians_per_count_needed("actual_position_rad")
        return None if not self.online else round(self._feedback.position) * per_count

    @property
    def actual_position_deg(self) -> float | None:  # type: ignore[override]
        """``actual_position`` as the output's angle in degrees; None while lost."""
        radians = self.actual_position_rad
        return None if radians is None else math.degrees(radians)

    @property
    def actual_position_m(self) -> float | None:  # type: ignore[override]
        """``actual_position`` as the output's travel in metres; None while lost."""
        per_radian = self._metres_per_radian_needed("actual_position_m")
        radians = self.actual_position_rad
        return None if radians is None else radians * per_radian

    @property
    def actual_velocity(self) -> float | None:  # type: ignore[override]
        """The motor speed in rpm from ``registers.actual_velocity``; None while lost.

        :class:`WrongModeError` when the map has no such register.
        """
        if self.registers.actual_velocity is None:
            raise WrongModeError(f"{self._who}: actual_velocity needs registers.actual_velocity in the map")
        return self._feedback.velocity if self.online else None

    @property
    def in_position(self) -> bool | None:
        """Enabled, standing at the target last handed over (the drive's in-position bit, read
        after that target was written); None while lost."""
        if not self.online:
            return None
        with self._lock:
            generation = self._target_generation
        return (self._state is DriveState.ENABLED and self._target_command is not None
                and self._feedback.generation == generation and bool(self._bit(self.registers.status_in_position_bit)))

    @property
    def target_reached(self) -> bool | None:
        """The same as :attr:`in_position` (the CiA 402 drive's name for it)."""
        return self.in_position

    @property
    def following_error(self) -> bool | None:
        """The drive reports a following error (its status bit); None while lost."""
        return self._bit(self.registers.status_following_error_bit) if self.online else None

    @property
    def homing_required(self) -> bool | None:
        """The drive says its position is not referenced; None while lost or without the bit."""
        return self._bit(self.registers.status_homing_required_bit) if self.online else None

    @property
    def homed(self) -> bool | None:
        """The drive says homing is done; None while lost or without the bit."""
        return self._bit(self.registers.status_homed_bit) if self.online else None

    @property
    def positive_limit(self) -> bool | None:
        """The positive limit switch is active; None while lost or without the bit."""
        return self._bit(self.registers.status_positive_limit_bit) if self.online else None

    @property
    def negative_limit(self) -> bool | None:
        """The negative limit switch is active; None while lost or without the bit."""
        return self._bit(self.registers.status_negative_limit_bit) if self.online else None

    def move_time_s(self, distance_counts: float) -> float | None:
        """How long the profile in force takes to move ``distance_counts`` from standstill to
        standstill (a trapezoid, or a triangle when the top speed is not reached); None when the
        drive keeps its own profile."""
        velocity, acceleration = self._profile
        if velocity is None or acceleration is None:
            return None
        return trapezoid_time_s(abs(distance_counts), velocity, acceleration)

    def diagnostics(self) -> dict[str, Any]:
        """Link health and counters, with the status and fault decoded for people."""
        age = time.monotonic() - self._feedback.time if self._feedback.time else None
        fault = self._fault
        return {
            "summary": ["state", "fault", "status_word", "position", "target", "last_error", "link"],
            "name": self.name,
            "link": self.settings.link.describe(),
            "online": self.online,
            "state": self._state.value,
            "fault": None if fault is None else {"value": fault.code, "text": f"{fault.code:#06x} {fault.text}"},
            "status_word": {"value": self._feedback.status, "text": self._describe_status()},
            "position": self.actual_position,
            "target": self._target_command,
            "feedback_age_ms": None if age is None else round(age * 1000, 1),
            "commands_pending": self._control_words.pending,
            **self._worker.snapshot(),
        }

    def _describe_status(self) -> str:
        registers = self.registers
        flags = [name for name, bit in (
            ("enabled", registers.status_enabled_bit),
            ("quick stop", registers.status_quick_stop_bit),
            ("fault", registers.status_fault_bit),
            ("in position", registers.status_in_position_bit),
            ("following error", registers.status_following_error_bit),
            ("homing required", registers.status_homing_required_bit),
            ("homed", registers.status_homed_bit),
            ("positive limit", registers.status_positive_limit_bit),
            ("negative limit", registers.status_negative_limit_bit),
        ) if bit is not None and self._feedback.status & (1 << bit)]
        return ", ".join(flags) or "disabled"


def trapezoid_time_s(distance: float, velocity: float, acceleration: float) -> float:
    """Time of a point-to-point move from standstill to standstill at most ``velocity`` and
    ``acceleration`` (equal deceleration): ``d / v + v / a`` when the top speed is reached
    (``d >= v² / a``), else ``2 √(d / a)``."""
    if distance <= 0:
        return 0.0
    if distance >= velocity * velocity / acceleration:
        return distance / velocity + velocity / acceleration
    return 2.0 * math.sqrt(distance / acceleration)


def _merged(writes: list[tuple[str, RegisterSpec, list[int]]]) -> list[tuple[str, int, list[int]]]:
    """Adjacent register writes joined into one (function 16), in address order; the control
    word goes last when it is not adjacent to the rest (a new target before the enable)."""
    ordered = sorted(writes[:-1], key=lambda write: write[1].address)
    runs: list[tuple[str, int, list[int]]] = []
    for name, spec, words in ordered:
        if runs and runs[-1][1] + len(runs[-1][2]) == spec.address:
            previous = runs[-1]
            runs[-1] = (f"{previous[0]}+{name}", previous[1], previous[2] + words)
        else:
            runs.append((name, spec.address, list(words)))
    name, spec, words = writes[-1]  # the control word
    for index, (names, address, run) in enumerate(runs):
        if address + len(run) == spec.address:
            runs[index] = (f"{names}+{name}", address, run + words)
            break
        if spec.address + len(words) == address:
            runs[index] = (f"{name}+{names}", spec.address, words + run)
            break
    else:
        runs.append((name, spec.address, list(words)))
    return runs


__all__ = ["ModbusPositionDrive", "ModbusPositionDriveSettings", "UnitsError", "trapezoid_time_s"]
