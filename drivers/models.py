"""Drives and batteries with no network behind them: stand-ins for stepped tests of a cart.

Real drivers run in real time (background exchanges, heartbeats, a simulated peer on a bus), so a
cart's loops on the fake clock of :class:`ladder.testing.SteppedHost` get models instead:

- :class:`ModelDrive` follows its commands one step per ``write()`` (each ``write()`` stands for
  ``tick_s`` seconds, the control loop's interval) in velocity, position or torque mode, with the
  commands, readings and refusals (:class:`~drivers.base.WrongModeError`) of a real drive in
  that mode, the scaled API of a ``units`` table (:class:`~drivers.units.ScaledMotion`, the
  CiA 402 driver's own), and keeps the safety rule of :class:`~drivers.base.CommandedDrive`: a
  drive that is lost forgets every command and comes back DISABLED. A test takes it offline,
  makes it stop following, or faults it, and reads what the cart commanded.
- :class:`ModelBattery` reports whatever the test sets.

A cart opens its devices in one method of its own (``open_devices()`` in the plugin guide's
examples); the test subclasses the cart and overrides that method to put models there.
"""

from __future__ import annotations

from typing import Any

from drivers.base import (
    Battery,
    CommandedDrive,
    DriveFault,
    DriveState,
    OperatingMode,
    WantedState,
    WrongModeError,
)
from drivers.units import DriveUnits, ScaledMotion, UnitsSettingError, finite_number


class ModelDrive(ScaledMotion, CommandedDrive):
    """A drive that follows its commands one ``tick_s`` step per ``write()``; no bus.

    Velocity mode: the velocity moves toward the command (rpm) by at most
    ``acceleration_rpm_s * tick_s`` per write, after a first-order lag of ``time_constant_s``
    (0: none). Position mode: the position (in position units, "counts") moves toward the target
    by at most ``position_speed_counts_s * tick_s`` per write, and ``target_reached`` holds as on
    a CiA 402 drive: enabled, at the last target handed over, within ``position_window``.
    Torque mode: the torque actual is the command (per mille) while enabled. In position mode
    ``actual_velocity`` is motor rpm: position units per minute over ``units.counts_per_revolution``
    (a unit is one revolution when the table does not say, as on the simulated CiA 402 drive of
    the bench).

    ``units`` (a :class:`~drivers.units.DriveUnits`, as in a CiA 402 drive's settings; pass
    ``settings.units`` of the drive it stands for) gives the scaled API: ``set_velocity_mps``,
    ``actual_position_m``, ``set_target_position_rad``, ... converting exactly as the real driver.

    Enabling takes ``enable_writes`` writes (ENABLING before ENABLED), as a real drive takes a
    few ticks. A target is handed over in two writes, as the CiA 402 set-point handshake takes a
    few ticks, so setting it again on every tick keeps ``target_reached`` false for good. A
    disabled drive drops its target; it is handed over again once enabled, unless the drive was
    lost meanwhile (then the cart must set it again), as the CiA 402 driver does.
    """

    def __init__(
        self,
        name: str = "model",
        *,
        mode: OperatingMode | str = OperatingMode.VELOCITY,
        tick_s: float = 0.02,
        acceleration_rpm_s: float = 6000.0,
        time_constant_s: float = 0.0,
        position_speed_counts_s: float = 1000.0,
        position_window: float = 1.0,
        enable_writes: int = 2,
        units: DriveUnits | None = None,
    ) -> None:
        super().__init__()
        self.name = name
        self._who = f"model drive {name!r}"
        self._mode = mode if isinstance(mode, OperatingMode) else OperatingMode(mode)
        if tick_s <= 0 or acceleration_rpm_s <= 0 or position_speed_counts_s <= 0:
            raise ValueError(f"model drive {name!r}: tick_s, acceleration_rpm_s and "
                             "position_speed_counts_s must be positive")
        self.tick_s = tick_s
        self.acceleration_rpm_s = acceleration_rpm_s
        self.time_constant_s = time_constant_s
        self.position_speed_counts_s = position_speed_counts_s
        self.position_window = position_window
        self.enable_writes = enable_writes
        units = units if units is not None else DriveUnits()
        try:
            units.validate()
        except UnitsSettingError as error:
            raise ValueError(f"{self._who}: units.{error.key} {error}") from None
        self._use_units(units)
        self._counts_per_revolution = units.counts_per_revolution or 1.0
        #: Set True to make the drive stop following its commands (a stuck axle).
        self.stuck = False
        self.velocity = 0.0  # rpm
        self.position = 0.0  # position units
        self.torque = 0  # per mille
        self.losses = 0
        self.writes = 0
        self.opened = False
        self.closed = False
        self._online = True
        self._fault: DriveFault | None = None
        self._enabled_writes = 0
        self._position_command = 0
        self._setpoint_new = False
        self._in_flight: int | None = None  # a target sent, not yet taken
        self._active_target: int | None = None  # the target taken and being approached
        self._torque_command = 0

    # -- what a test does to the drive ----------------------------------------------------------

    @property
    def online(self) -> bool:
        """False while the drive is lost; setting False applies the safety rule (see the class)."""
        return self._online

    @online.setter
    def online(self, online: bool) -> None:
        was_online, self._online = self._online, online
        if self._watch_for_loss(was_online, "model taken offline"):
            self.losses += 1

    def inject_fault(self, text: str = "model fault", code: int = 0x1000) -> None:
        """Go to FAULT with this fault until ``reset_fault()`` is asked and sent by a ``write()``."""
        self._fault = DriveFault(code=code, text=f"{self.name}: {text}", time=0.0)

    @property
    def velocity_setpoint(self) -> float:
        """The velocity command in rpm as the cart last set it (whether or not enabled)."""
        return self._command_rpm

    @property
    def position_setpoint(self) -> int:
        """The target position as the cart last set it."""
        return self._position_command

    @property
    def torque_setpoint(self) -> int:
        """The torque command in per mille as the cart last set it."""
        return self._torque_command

    # -- Drive ------------------------------------------------------------------------------------

    def open(self) -> None:
        self.opened = True

    def read(self) -> None:
        """Nothing to take in: the state is the model's own."""

    def write(self) -> None:
        """Advance the model by one ``tick_s`` toward the commands."""
        self.writes += 1
        if not self._online or self.closed:
            return
        if self._take_reset_request():  # the reset edge goes out with this write
            self._fault = None
        if self._wanted is WantedState.ENABLED and self._fault is None:
            self._enabled_writes += 1
        else:
            self._enabled_writes = 0
        enabled = self.state is DriveState.ENABLED
        if self._mode is OperatingMode.POSITION:
            self._step_position(enabled)
        elif self._mode is OperatingMode.TORQUE:
            self.torque = self._torque_command if enabled else 0
            self._step_velocity(0.0)
        else:
            self._step_velocity(self.velocity_command if enabled else 0.0)

    def _step_velocity(self, target: float) -> None:
        if self.stuck:
            return
        wanted = target - self.velocity
        if self.time_constant_s > 0:
            wanted *= min(1.0, self.tick_s / self.time_constant_s)
        limit = self.acceleration_rpm_s * self.tick_s
        self.velocity += max(-limit, min(limit, wanted))

    def _step_position(self, enabled: bool) -> None:
        if not enabled:
            if self._in_flight is not None or self._active_target is not None:
                self._setpoint_new = True  # dropped; handed over again once enabled
                self._in_flight = None
                self._active_target = None
            self.velocity = 0.0
            return
        # The set-point handshake takes two writes: one sends the target, the next sees it taken.
        if self._in_flight is not None:
            self._active_target, self._in_flight = self._in_flight, None
        elif self._setpoint_new:
            self._setpoint_new = False
            self._in_flight = self._position_command
        if self.stuck or self._active_target is None:
            self.velocity = 0.0
            return
        step = self.position_speed_counts_s * self.tick_s
        error = self._active_target - self.position
        moved = max(-step, min(step, error))
        self.position += moved
        self.velocity = moved / self.tick_s * 60.0 / self._counts_per_revolution

    def close(self) -> None:
        self._forget_commands()
        self.closed = True

    def _forget_commands(self) -> None:
        super()._forget_commands()
        self._torque_command = 0
        self._setpoint_new = False
        self._in_flight = None
        self._active_target = None
        self._enabled_writes = 0

    @property
    def state(self) -> DriveState:
        if not self._online or self.closed:
            return DriveState.OFFLINE
        if self._fault is not None:
            return DriveState.FAULT
        if self._wanted is WantedState.QUICK_STOP:
            return DriveState.QUICK_STOP
        if self._wanted is WantedState.ENABLED:
            return DriveState.ENABLED if self._enabled_writes >= self.enable_writes else DriveState.ENABLING
        return DriveState.DISABLED

    @property
    def actual_velocity(self) -> float:
        return self.velocity

    @property
    def fault(self) -> DriveFault | None:
        return self._fault if self._online else None

    def diagnostics(self) -> dict[str, Any]:
        return {"state": self.state.value, "mode": self._mode.value, "writes": self.writes,
                "losses": self.losses, "errors": 0}

    # -- the modes -------------------------------------------------------------------------------

    @property
    def operating_mode(self) -> OperatingMode:
        """The mode the model was made for."""
        return self._mode

    def _require_mode(self, mode: OperatingMode, what: str) -> None:
        if self._mode is not mode:
            raise WrongModeError(
                f"{self._who}: {what} needs mode {mode.value!r}; this drive is set "
                f"up for {self._mode.value!r}"
            )

    def set_velocity(self, rpm: float) -> None:
        """Set the velocity command in motor rpm (velocity mode only)."""
        self._require_mode(OperatingMode.VELOCITY, "set_velocity()")
        super().set_velocity(rpm)

    def set_target_position(self, counts: int) -> None:
        """Move to ``counts`` (absolute, position units): position mode only; see the class."""
        self._require_mode(OperatingMode.POSITION, "set_target_position()")
        self._position_command = round(finite_number(counts, self._who, "target position"))
        self._setpoint_new = True

    def set_target_torque(self, per_mille: int) -> None:
        """Set the torque command in per mille of rated torque: torque mode only."""
        self._require_mode(OperatingMode.TORQUE, "set_target_torque()")
        self._torque_command = round(finite_number(per_mille, self._who, "target torque"))

    @property
    def actual_position(self) -> int:
        """The position in position units (position mode only)."""
        self._require_mode(OperatingMode.POSITION, "actual_position")
        return round(self.position)

    @property
    def actual_torque(self) -> int:
        """The torque in per mille of rated torque (torque mode only)."""
        self._require_mode(OperatingMode.TORQUE, "actual_torque")
        return self.torque

    @property
    def target_reached(self) -> bool:
        """Enabled, at the last target handed over, within ``position_window`` (position mode only)."""
        self._require_mode(OperatingMode.POSITION, "target_reached")
        return (
            self.state is DriveState.ENABLED
            and not self._setpoint_new
            and self._in_flight is None
            and self._active_target == self._position_command
            and abs(self.position - self._position_command) <= self.position_window
        )


class ModelBattery(Battery):
    """A battery whose measurements are what the test sets; ``online = False`` makes it silent."""

    def __init__(
        self,
        name: str = "model-bms",
        *,
        state_of_charge: float = 80.0,
        voltage: float = 48.0,
        current: float = 5.0,
        temperature: float = 25.0,
    ) -> None:
        self.name = name
        self._state_of_charge = state_of_charge
        self._voltage = voltage
        self._current = current
        self._temperature = temperature
        self._online = True
        self.reads = 0
        self.opened = False
        self.closed = False

    def open(self) -> None:
        self.opened = True

    def read(self) -> None:
        self.reads += 1

    def close(self) -> None:
        self.closed = True

    @property
    def online(self) -> bool:
        return self._online

    @online.setter
    def online(self, online: bool) -> None:
        self._online = online

    @property
    def state_of_charge(self) -> float:
        return self._state_of_charge

    @state_of_charge.setter
    def state_of_charge(self, percent: float) -> None:
        self._state_of_charge = percent

    @property
    def voltage(self) -> float:
        return self._voltage

    @voltage.setter
    def voltage(self, volts: float) -> None:
        self._voltage = volts

    @property
    def current(self) -> float:
        return self._current

    @current.setter
    def current(self, amperes: float) -> None:
        self._current = amperes

    @property
    def temperature(self) -> float:
        return self._temperature

    @temperature.setter
    def temperature(self, celsius: float) -> None:
        self._temperature = celsius

    def diagnostics(self) -> dict[str, Any]:
        return {"name": self.name, "online": self._online, "reads": self.reads}


__all__ = ["ModelBattery", "ModelDrive"]
