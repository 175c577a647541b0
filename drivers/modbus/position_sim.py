"""A simulated Modbus position servo, the peer of :class:`drivers.modbus.position.ModbusPositionDrive`.

Its register layout is the same :class:`~drivers.modbus.registers.ServoRegisterMap` the driver
reads, so a config entry for a servo also gives its simulator; it is served, like the velocity
drive, by :class:`drivers.modbus.sim.SimulatedModbusServer` (TCP on loopback, or RTU), next to
other peers at their own unit ids. The model is integrated lazily, on each access.

Behaviour:

- control word bit ``control_enable_bit`` powers the axis, which then follows its target on a
  trapezoidal profile (profile velocity and acceleration from their registers where the map has
  them, else :class:`ServoDynamics`); ``control_quick_stop_bit`` brakes it at
  ``quick_stop_counts_s2`` and holds; a rising edge of ``control_fault_reset_bit`` clears a fault;
- disabled, faulted or in quick stop it holds where it stands (a servo's brake): it never drifts
  back to 0 as a VFD's speed runs down;
- status: enabled, quick stop, fault, in position (enabled, the profile done, within
  ``position_window`` counts of the target), following error, homing required / homed, the limit
  switches; the fault-code register shows the code;
- no write for ``watchdog_s`` while enabled: fault 0x7500, as the velocity drive;
- a profile velocity above ``max_velocity_counts_s``, or a profile of 0, is refused with 0x03.

Faults (for tests and the bench): :meth:`SimulatedServo.inject_fault` (a code; it brakes and
holds), ``stall`` (the axis stops moving and the drive does not notice: in position never comes),
:meth:`SimulatedServo.block_load` (the load blocks: the profile runs on, and once it leads the
axis by more than ``following_error_window`` counts the drive trips with its following-error bit
and fault 0x8611, CiA 402's code for it; the fault reset frees the load),
:meth:`SimulatedServo.close_limit` / :meth:`~SimulatedServo.open_limit` (a limit switch closes
where the axis is now: active while the axis is at or beyond that point; the drive stops at once
and moves only away from it), and the station faults every peer has (``silent``,
``raise_exception``).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Literal

from pymodbus.constants import ExcCodes

from drivers.modbus.registers import ServoRegisterMap
from drivers.modbus.sim import COMM_TIMEOUT_FAULT, _Peer

logger = logging.getLogger("ladder.drivers.modbus.sim")

#: CiA 402's error code for a following error (also shown by many Modbus servos).
FOLLOWING_ERROR_FAULT = 0x8611
#: The longest integration step (s): profiles are integrated in steps this short at most.
_STEP_S = 0.001


@dataclass
class ServoDynamics:
    """The simulated servo's own profile and limits (the profile registers, where mapped, win)."""

    profile_velocity_counts_s: float = 20000.0
    profile_acceleration_counts_s2: float = 40000.0
    quick_stop_counts_s2: float = 200000.0
    max_velocity_counts_s: float = 200000.0
    position_window: float = 10.0
    following_error_window: float = 2000.0
    counts_per_revolution: float = 10000.0  # for an actual_velocity register in rpm
    watchdog_s: float = 1.0


class SimulatedServo(_Peer):
    """A position servo's register behaviour (see the module docstring)."""

    def __init__(
        self,
        registers: ServoRegisterMap | None = None,
        dynamics: ServoDynamics | None = None,
        device_id: int = 1,
        position: float = 0.0,
        homed: bool = True,
        clock=time.monotonic,
    ) -> None:
        super().__init__(device_id)
        self.register_map = registers or ServoRegisterMap()
        self.registers = self.register_map.named_registers()
        self.dynamics = dynamics or ServoDynamics()
        self._clock = clock
        self._last_step = clock()
        self._last_write = clock()
        self.control = 0
        self.target = float(position)
        self.position = float(position)  # the axis
        self.reference = float(position)  # the profile generator's position
        self.velocity = 0.0  # of the profile, counts/s
        self.profile_velocity = self.dynamics.profile_velocity_counts_s
        self.profile_acceleration = self.dynamics.profile_acceleration_counts_s2
        self.fault_code = 0
        self.homed = homed
        self.stall = False
        self.load_blocked = False
        self.following_error = False
        #: Where each limit switch closed (the axis is at or beyond it: active), None: open.
        self.limit_at: dict[str, float | None] = {"positive": None, "negative": None}
        self.writes = 0
        self.fault_resets = 0
        self.control_words: deque[int] = deque(maxlen=1024)
        self.targets: deque[float] = deque(maxlen=1024)

    # --- fault injection -------------------------------------------------------------------

    def inject_fault(self, code: int) -> None:
        """Put the drive in FAULT with ``code`` (it brakes and holds); 0 clears it."""
        with self.lock:
            self._step()
            self.fault_code = code
            if code == 0:
                self.following_error = False

    def block_load(self) -> None:
        """The load blocks: the axis stops while the profile runs on, until the following-error trip."""
        with self.lock:
            self._step()
            self.load_blocked = True

    def close_limit(self, side: Literal["positive", "negative"]) -> None:
        """A limit switch closes where the axis stands now (see the module docstring)."""
        with self.lock:
            self._step()
            self.limit_at[side] = self.position

    def open_limit(self, side: Literal["positive", "negative"] | None = None) -> None:
        """The limit switch (both, when None) is taken away."""
        with self.lock:
            self._step()
            for name in ([side] if side else list(self.limit_at)):
                self.limit_at[name] = None

    # --- the model -------------------------------------------------------------------------

    def _bit(self, word: int, bit: int) -> bool:
        return bool(word & (1 << bit))

    @property
    def enabled(self) -> bool:
        """Power stage on: enable bit set and no fault."""
        return self._bit(self.control, self.register_map.control_enable_bit) and not self.fault_code

    @property
    def quick_stop(self) -> bool:
        """In quick stop: enabled with the quick-stop bit."""
        return self.enabled and self._bit(self.control, self.register_map.control_quick_stop_bit)

    def limit_active(self, side: str) -> bool:
        """Whether that limit switch is active now."""
        at = self.limit_at[side]
        if at is None:
            return False
        return self.position >= at if side == "positive" else self.position <= at

    @property
    def in_position(self) -> bool:
        """Enabled, the profile done, within ``position_window`` of the target."""
        return (self.enabled and not self.quick_stop and self.velocity == 0.0 and self.reference == self.target
                and abs(self.target - self.position) <= self.dynamics.position_window)

    def _step(self) -> None:
        now = self._clock()
        elapsed = max(0.0, now - self._last_step)
        self._last_step = now
        if self.enabled and now - self._last_write > self.dynamics.watchdog_s:
            logger.warning("sim servo: no write for %.2f s, communication fault", self.dynamics.watchdog_s)
            self.fault_code = COMM_TIMEOUT_FAULT
        while elapsed > 0:
            step = min(elapsed, _STEP_S)
            elapsed -= step
            self._advance(step)

    def _advance(self, dt: float) -> None:
        if not self.enabled:  # disabled or faulted: the brake holds the axis where it stands
            self.velocity = 0.0
            self.reference = self.position
            return
        if self.quick_stop:
            self.velocity = _toward_zero(self.velocity, self.dynamics.quick_stop_counts_s2 * dt)
        elif self.stall:
            self.velocity = 0.0
            self.reference = self.position
            return
        else:
            self.velocity = _profile_velocity(self.target - self.reference, self.velocity,
                                              self.profile_velocity, self.profile_acceleration, dt)
        for side, sign in (("positive", 1.0), ("negative", -1.0)):
            if self.limit_active(side) and self.velocity * sign > 0:  # stops at once at the switch
                self.velocity = 0.0
                self.reference = self.position
        previous = self.reference
        self.reference += self.velocity * dt
        if (self.target - previous) * (self.target - self.reference) <= 0 and abs(self.velocity) <= \
                self.profile_acceleration * dt * 2:
            self.reference, self.velocity = self.target, 0.0  # arrived
        if not self.load_blocked:
            self.position = self.reference
        elif abs(self.reference - self.position) > self.dynamics.following_error_window:
            self.following_error = True
            self.fault_code = FOLLOWING_ERROR_FAULT
            logger.info("sim servo: following error (profile %.0f, axis %.0f counts)", self.reference, self.position)
            self.velocity, self.reference = 0.0, self.position

    def values(self) -> dict[str, float]:
        self._step()
        rpm = self.velocity / self.dynamics.counts_per_revolution * 60.0 if self.position == self.reference else 0.0
        return {"actual_position": self.position, "actual_velocity": rpm}

    def raw_values(self) -> dict[str, int]:
        register_map = self.register_map
        status = 0
        if self.fault_code:
            status |= 1 << register_map.status_fault_bit
        elif self.enabled:
            status |= 1 << register_map.status_enabled_bit
            if self.quick_stop:
                status |= 1 << register_map.status_quick_stop_bit
        if self.in_position:
            status |= 1 << register_map.status_in_position_bit
        if self.following_error:
            status |= 1 << register_map.status_following_error_bit
        for bit, value in ((register_map.status_homing_required_bit, not self.homed),
                           (register_map.status_homed_bit, self.homed),
                           (register_map.status_positive_limit_bit, self.limit_active("positive")),
                           (register_map.status_negative_limit_bit, self.limit_active("negative"))):
            if bit is not None and value:
                status |= 1 << bit
        return {"status": status, "fault_code": self.fault_code}

    def on_write(self, words: dict[str, list[int]]) -> ExcCodes | None:
        self._step()
        profile = {}
        for name in ("profile_velocity", "profile_acceleration"):
            if name in words:
                value = self.registers[name].decode(words[name])
                if value <= 0 or (name == "profile_velocity" and value > self.dynamics.max_velocity_counts_s):
                    return ExcCodes.ILLEGAL_VALUE
                profile[name] = value
        self.profile_velocity = profile.get("profile_velocity", self.profile_velocity)
        self.profile_acceleration = profile.get("profile_acceleration", self.profile_acceleration)
        if "target" in words:
            self.target = self.registers["target"].decode(words["target"])
            self.targets.append(self.target)
        if "control" in words:
            control = self.registers["control"].decode_raw(words["control"])
            reset_bit = self.register_map.control_fault_reset_bit
            if self._bit(control, reset_bit) and not self._bit(self.control, reset_bit):
                self.fault_code = 0
                self.following_error = False
                self.load_blocked = False
                self.fault_resets += 1
            self.control = control
            self.control_words.append(control)
        self._last_write = self._clock()
        self.writes += 1
        return None


def _toward_zero(velocity: float, change: float) -> float:
    return 0.0 if abs(velocity) <= change else velocity - math.copysign(change, velocity)


def _profile_velocity(remaining: float, velocity: float, maximum: float, acceleration: float, dt: float) -> float:
    """The next velocity of a trapezoidal profile with ``remaining`` counts to go."""
    if remaining == 0.0 and velocity == 0.0:
        return 0.0
    direction = math.copysign(1.0, remaining) if remaining else -math.copysign(1.0, velocity)
    if velocity * direction < 0:  # moving away from the target: brake first
        return _toward_zero(velocity, acceleration * dt)
    speed = abs(velocity)
    stopping = speed * speed / (2.0 * acceleration)
    if abs(remaining) <= stopping + speed * dt:
        return direction * max(speed - acceleration * dt, min(speed, acceleration * dt))
    return direction * min(speed + acceleration * dt, maximum)


__all__ = ["FOLLOWING_ERROR_FAULT", "ServoDynamics", "SimulatedServo"]
