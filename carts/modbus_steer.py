"""A tugger: the Modbus VFD cart (:mod:`carts.modbus_vfd`) with a steering axis on a Modbus
position servo (:class:`drivers.modbus.ModbusPositionDrive`).

The traction loops are the single-axis cart's; the ``Steering`` loop (50 Hz) turns the steering
command (degrees, upper IO) into the servo's target through its ``units`` table and reports the
angle (lower IO; unknown, None, while the servo is lost). Its protective stop
(:class:`carts.common.ProtectiveStop`) has these causes: the servo lost or faulted, a following
error, a limit switch active with the command pointing further into it, and a move not in
position within its profile time (the trapezoid of ``[steer]``'s rate and acceleration) plus
``in_position_margin_ms``. While it holds, the servo holds where it stands and the traction is
held at zero too; both end only on a rising edge of ``reset_faults`` once the causes are gone.

Configs: ``carts/configs/modbus_steer.real.toml`` (VFD and servo on one RTU line, BMS behind a
TCP gateway), ``carts/configs/modbus_steer.bench.toml`` (all three simulated behind one loopback
TCP server in a child process).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from carts.common import (
    LOST_STATES,
    ProtectiveStop,
    clamp,
    drive_diagnostics,
    stop_and_close,
    toast_fault_texts,
)
from carts.config import read_cart_config
from carts.modbus_vfd import ModbusVfdCart
from carts.single_axis import TractionSettings
from drivers.base import DriveState
from drivers.config import ConfigError, Range, setting
from drivers.modbus.battery import ModbusBattery, ModbusBatterySettings
from drivers.modbus.drive import ModbusDrive, ModbusDriveSettings
from drivers.modbus.link import check_unit_ids
from drivers.modbus.position import ModbusPositionDrive, ModbusPositionDriveSettings
from ladder import LadderLogic, lower_io, monitor, upper_io, use_ladder_logic


@dataclass(frozen=True)
class SteerSettings:
    """How the cart steers (the ``[steer]`` table)."""

    RANGES: ClassVar[dict[str, Range]] = {
        "max_angle_deg": Range(0, 180, minimum_exclusive=True),
        "rate_dps": Range(0, minimum_exclusive=True),
        "acceleration_dps2": Range(0, minimum_exclusive=True),
        "in_position_margin_ms": Range(0, 60_000),
    }

    max_angle_deg: float = setting(35.0, unit="°", doc="the steering command is limited to ± this")
    rate_dps: float = setting(30.0, unit="°/s", doc="the servo's profile velocity, of the steered wheel")
    acceleration_dps2: float = setting(60.0, unit="°/s²", doc="the servo's profile acceleration and deceleration")
    in_position_margin_ms: float = setting(500.0, unit="ms", doc="a move not in position within its profile time plus this stops the cart")


@dataclass(frozen=True)
class ModbusSteerConfig:
    """The config file: ``[cart]``, ``[traction]`` (the VFD), ``[steering]`` (the servo),
    ``[steer]`` (how it steers), ``[battery]`` (the BMS, optional)."""

    traction: ModbusDriveSettings
    steering: ModbusPositionDriveSettings
    cart: TractionSettings = field(default_factory=TractionSettings)
    steer: SteerSettings = field(default_factory=SteerSettings)
    battery: ModbusBatterySettings | None = None


class ModbusSteerCart(ModbusVfdCart):
    """One Modbus VFD traction drive, one Modbus position servo steering, a Modbus BMS."""

    steer_cmd = upper_io(0.0, minimum=-90.0, maximum=90.0, unit="°", description="commanded steering angle")
    steering_angle = lower_io(0.0, unit="°", description="measured steering angle; None while the servo is lost")
    steering_in_position = lower_io(False, description="the servo stands at the commanded angle; None while lost")
    steering_stop_reason = monitor("", description="why steering holds, empty when it follows")
    steering_state = monitor("")

    servo: ModbusPositionDrive | None = None
    steer: SteerSettings = SteerSettings()
    #: The steering loop's verdict, read by the traction loop (a string: one assignment).
    _steering_hold = ""

    @classmethod
    def check_config(cls, config: Mapping[str, Any], source: str) -> ModbusSteerConfig:  # type: ignore[override]
        """The config read and checked; a ConfigError naming ``source``, table, key and value."""
        settings = read_cart_config(ModbusSteerConfig, config, source)
        links = {"traction": settings.traction.link, "steering": settings.steering.link}
        if settings.battery is not None:
            links["battery"] = settings.battery.link
        check_unit_ids(links, source)
        if settings.steering.units.counts_per_revolution is None:
            raise ConfigError(f"{source}: steering.units", "counts_per_revolution",
                              "required: the cart steers in degrees")
        return settings

    def init(self) -> None:
        settings = self.check_config(self.config, "config")
        self.traction = settings.cart
        self.steer = settings.steer
        self.drive = ModbusDrive(settings.traction)
        self.drive.open()
        self.servo = ModbusPositionDrive(settings.steering)
        self.servo.open()
        self.servo.set_profile_rad(math.radians(self.steer.rate_dps), math.radians(self.steer.acceleration_dps2))
        if settings.battery is not None:
            self.battery = ModbusBattery(settings.battery)
            self.battery.open()

    def shutdown(self) -> None:
        stop_and_close([self.drive, self.servo], [self.battery], who=type(self).__name__)

    def other_stop_causes(self) -> list[str]:
        hold = self._steering_hold
        return [f"steering: {hold}"] if hold and hold != "disabled" else []

    def diagnostics(self) -> dict[str, dict[str, Any]]:
        devices = super().diagnostics()
        if self.servo is not None:
            devices[self.servo.name] = drive_diagnostics(self.servo)
        return devices

    @use_ladder_logic(interval_ms=20)
    class Steering(LadderLogic["ModbusSteerCart"]):
        def __init__(self) -> None:
            self.protective_stop = ProtectiveStop()
            self.sent_deg: float | None = None
            self.deadline_ms: float | None = None
            self.late = False

        def operation(self, iteration: int) -> None:
            cart = self.cart
            servo = cart.servo
            steer = cart.steer
            servo.read()
            if iteration == 0:
                self.sent_deg, self.deadline_ms, self.late = None, None, False
            state = servo.state
            angle = servo.actual_position_deg
            wanted = clamp(cart.steer_cmd, steer.max_angle_deg)
            self.trigger_if_changed(lambda: state in LOST_STATES, self.on_lost_changed)
            toast_fault_texts(self, (servo,))  # a fault code's text, ...
            self.switcher_trigger(cart.reset_faults, servo.reset_fault)

            causes = []
            if state in LOST_STATES:
                cause = f"servo {servo.name} {state.value}"
                if servo.fault is not None:
                    cause += f": {servo.fault.text}"
                causes.append(cause)
            if servo.following_error:
                causes.append(f"servo {servo.name} following error")
            if angle is not None:
                for side, active, sign in (("positive", servo.positive_limit, 1.0),
                                           ("negative", servo.negative_limit, -1.0)):
                    if active and (wanted - angle) * sign > 0:
                        causes.append(f"servo {servo.name} at its {side} limit switch")
            if self.late:
                causes.append(f"servo {servo.name} not in position within its profile time")
            stop = self.protective_stop
            reason = stop.update(causes, cart.enabled, cart.reset_faults, self.now_ms)
            if stop.latched_by is None:
                self.late = False
            self.trigger_if_changed(lambda: stop.waiting_for_reset, self.on_waiting_for_reset)
            cart.steering_stop_reason = reason
            cart._steering_hold = reason

            if cart.enabled and state is not DriveState.FAULT:
                servo.enable()
            else:
                servo.disable()
            if reason or state is not DriveState.ENABLED:
                if servo.actual_position is not None and reason:
                    servo.set_target_position(servo.actual_position)  # hold where it stands
                self.sent_deg, self.deadline_ms = None, None
            else:
                if self.sent_deg != wanted:
                    servo.set_target_position_deg(wanted)
                    distance = abs(servo.target_position - servo.actual_position)
                    move_s = servo.move_time_s(distance) or 0.0
                    self.deadline_ms = self.now_ms + move_s * 1000.0 + steer.in_position_margin_ms
                    self.sent_deg = wanted
                if self.deadline_ms is not None:
                    if servo.in_position:
                        self.deadline_ms = None
                    elif self.now_ms > self.deadline_ms:
                        self.late = True
                        self.deadline_ms = None
                        cart.toast(f"servo {servo.name} not in position within its profile time: cart stopped",
                                   level="warning")
            servo.write()
            cart.steering_angle = angle
            cart.steering_in_position = servo.in_position
            cart.steering_state = state.value

        def on_lost_changed(self, lost: bool) -> None:
            servo = self.cart.servo
            if lost:
                self.cart.toast(f"servo {servo.name} {servo.state.value}: cart stopped", level="error")
            else:
                self.cart.toast(f"servo {servo.name} back")

        def on_waiting_for_reset(self, waiting: bool) -> None:
            if waiting:
                self.cart.toast(f"steering cause gone ({self.protective_stop.latched_by}): held until "
                                "reset_faults rises (or enabled goes off and on)", level="warning")
