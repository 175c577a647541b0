"""The loops of a cart with one traction drive, whatever its protocol.

:class:`SingleAxisCart` is the base of the Modbus VFD cart (:mod:`carts.modbus_vfd`) and the
serial-drive cart (:mod:`carts.serial_drive`): a subclass opens ``self.drive`` (any
:class:`drivers.base.Drive`) and, if it has one, ``self.battery`` in ``init()``. The loops it
declares here are found on the subclass like its own (loops are looked up through the classes a
cart inherits from).

- ``Control`` (50 Hz): speed command (upper IO) → ramped, limited wheel speed → drive; actual
  speed → lower IO; a ``daemon_val`` stops the cart and toasts when the wheel stops following;
  a lost or faulted drive stops the cart; after either the cart stays at zero until
  ``reset_faults`` rises or ``enabled`` goes off and on (``carts.common.ProtectiveStop``).
- ``Battery`` (5 Hz): state of charge and voltage, low battery with hysteresis (limits speed).
- ``Diagnostics`` (1 Hz): the drive's state and link error counters as monitor fields.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from carts.common import (
    LOST_STATES,
    ProtectiveStop,
    battery_diagnostics,
    clamp,
    drive_diagnostics,
    motor_rpm_to_wheel_mps,
    ramp,
    stop_and_close,
    toast_fault_texts,
    toast_protective_stop,
    watch_battery,
    wheel_mps_to_motor_rpm,
)
from drivers.base import Drive, DriveState
from drivers.config import Range
from ladder import CartDefinition, LadderLogic, lower_io, monitor, upper_io, use_ladder_logic


def _setting_error(key: str, message: str) -> ValueError:
    error = ValueError(message)
    error.key = key  # type: ignore[attr-defined]  # named in the ConfigError
    return error


@dataclass(frozen=True)
class TractionSettings:
    """Geometry, limits and behaviour of a one-drive cart (the ``[cart]`` table)."""

    wheel_radius_m: float = 0.1
    gear_ratio: float = 20.0  # motor turns per wheel turn
    direction: int = 1  # +1 or -1: which way the motor turns for forward travel
    max_speed_mps: float = 1.5
    max_acceleration_mps2: float = 0.5
    follow_tolerance_mps: float = 0.1
    follow_timeout_ms: float = 700.0
    low_battery_percent: float = 20.0
    battery_recovered_percent: float = 30.0
    low_battery_delay_ms: float = 2000.0
    low_battery_speed_factor: float = 0.25

    RANGES: ClassVar[dict[str, Range]] = {
        "low_battery_delay_ms": Range(0, 3_600_000),
        "low_battery_speed_factor": Range(0, 1),  # a share of the speed limit: never above it
    }

    def validate(self) -> None:
        for key in ("wheel_radius_m", "gear_ratio", "max_speed_mps", "max_acceleration_mps2",
                    "follow_tolerance_mps", "follow_timeout_ms"):
            if getattr(self, key) <= 0:
                raise _setting_error(key, f"must be positive, got {getattr(self, key)!r}")
        if self.direction not in (1, -1):
            raise _setting_error("direction", f"must be 1 or -1, got {self.direction!r}")
        if not 0 <= self.low_battery_percent < self.battery_recovered_percent <= 100:
            raise _setting_error(
                "battery_recovered_percent",
                f"must be above low_battery_percent ({self.low_battery_percent}) and at most 100, "
                f"got {self.battery_recovered_percent!r}",
            )


class SingleAxisCart(CartDefinition):
    """A cart pushed by one drive: speed command in, measured speed out."""

    speed_cmd = upper_io(0.0, minimum=-2.0, maximum=2.0, unit="m/s", description="commanded speed")
    enabled = upper_io(True, description="drive powered; false disables it")
    reset_faults = upper_io(False, description="a rising edge resets a faulted drive")

    speed = lower_io(0.0, unit="m/s", description="measured at the wheel")
    state_of_charge = lower_io(0.0, unit="%")
    battery_voltage = lower_io(0.0, unit="V")

    stop_reason = monitor("", description="why the cart is held at zero, empty when driving")
    low_battery = monitor(False)
    drive_state = monitor("")
    link_errors = monitor(0)

    drive: Drive | None = None
    battery: Battery | None = None
    traction: TractionSettings = TractionSettings()

    def other_stop_causes(self) -> list[str]:
        """Causes of a protective stop of the traction beyond its own drive's (another axis lost,
        at a limit): a subclass with more axes names them here; none by default."""
        return []

    def shutdown(self) -> None:
        stop_and_close([self.drive], [self.battery], who=type(self).__name__)

    def diagnostics(self) -> dict[str, dict[str, Any]]:
        devices: dict[str, dict[str, Any]] = {}
        if self.drive is not None:
            devices[self.drive.name] = drive_diagnostics(self.drive)
        if self.battery is not None:
            devices[self.battery.name] = battery_diagnostics(self.battery)
        return devices

    @use_ladder_logic(interval_ms=20)
    class Control(LadderLogic["SingleAxisCart"]):
        def __init__(self) -> None:
            self.command_mps = 0.0
            self.last_tick_ms: float | None = None
            self.follow_tripped = False
            self.protective_stop = ProtectiveStop()

        def operation(self, iteration: int) -> None:
            cart = self.cart
            drive = cart.drive
            traction = cart.traction
            drive.read()
            if iteration == 0:
                self.command_mps = 0.0
                self.last_tick_ms = None
                self.follow_tripped = False
            elapsed_s = 0.0 if self.last_tick_ms is None else (self.now_ms - self.last_tick_ms) / 1000.0
            self.last_tick_ms = self.now_ms
            actual_mps = traction.direction * motor_rpm_to_wheel_mps(
                drive.actual_velocity, traction.wheel_radius_m, traction.gear_ratio)

            state = drive.state
            self.trigger_if_changed(lambda: state in LOST_STATES, self.on_lost_changed)
            toast_fault_texts(self, (drive,))  # STO active: drive cannot enable, ...
            self.switcher_trigger(cart.reset_faults, drive.reset_fault)
            causes = []
            if state in LOST_STATES:
                cause = f"drive {drive.name} {state.value}"
                if drive.fault is not None:
                    cause += f": {drive.fault.text}"
                causes.append(cause)
            if self.follow_tripped:
                causes.append("wheel not following its command")
            causes += cart.other_stop_causes()
            stop = self.protective_stop
            reason = stop.update(causes, cart.enabled, cart.reset_faults, self.now_ms)
            toast_protective_stop(self, stop)
            cart.stop_reason = reason

            if reason:
                self.command_mps = 0.0  # the drive brakes on its own ramp
            else:
                factor = traction.low_battery_speed_factor if cart.low_battery else 1.0
                target = clamp(cart.speed_cmd, traction.max_speed_mps * factor)
                self.command_mps = ramp(self.command_mps, target, traction.max_acceleration_mps2 * elapsed_s)

            if cart.enabled and state is not DriveState.FAULT:
                drive.enable()
            else:
                drive.disable()
            drive.set_velocity(traction.direction * wheel_mps_to_motor_rpm(
                self.command_mps, traction.wheel_radius_m, traction.gear_ratio))
            expected = self.command_mps if state is DriveState.ENABLED else actual_mps
            self.daemon_val(expected, actual_mps, traction.follow_tolerance_mps, traction.follow_timeout_ms,
                            self.on_follow)
            drive.write()
            # An offline drive has no speed reading: unknown (None), not zero.
            cart.speed = None if state is DriveState.OFFLINE else actual_mps

        def on_follow(self, agree: bool) -> None:
            self.follow_tripped = not agree
            if agree:
                self.cart.toast("wheel follows again")
            else:
                self.cart.toast("wheel does not follow its command: cart stopped", level="warning")

        def on_lost_changed(self, lost: bool) -> None:
            drive = self.cart.drive
            if lost:
                self.cart.toast(f"drive {drive.name} {drive.state.value}: cart stopped", level="error")
            else:
                self.cart.toast(f"drive {drive.name} back")

    @use_ladder_logic(interval_ms=200)
    class Battery(LadderLogic["SingleAxisCart"]):
        def operation(self, iteration: int) -> None:
            watch_battery(
                self, self.cart.battery, self.cart.traction,
                low_toast="battery low ({state_of_charge:.0f} %): speed limited",
                recovered_toast="battery recovered ({state_of_charge:.0f} %): full speed",
            )

    @use_ladder_logic(interval_ms=1000)
    class Diagnostics(LadderLogic["SingleAxisCart"]):
        def operation(self, iteration: int) -> None:
            cart = self.cart
            drive = cart.drive
            cart.drive_state = drive.state.value
            counters = drive.diagnostics()
            cart.link_errors = int(sum(
                value for key, value in counters.items()
                if key.endswith("errors") and isinstance(value, int) and not isinstance(value, bool)
            ))
