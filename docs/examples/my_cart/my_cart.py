"""The smallest useful cart: one Modbus VFD pushes it; speed command in, measured speed out."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from carts.common import (
    LOST_STATES,
    ProtectiveStop,
    drive_diagnostics,
    motor_rpm_to_wheel_mps,
    stop_and_close,
    wheel_mps_to_motor_rpm,
)
from carts.config import read_cart_config
from drivers.base import DriveState
from drivers.modbus import ModbusDrive, ModbusDriveSettings
from ladder import CartDefinition, LadderLogic, lower_io, monitor, upper_io, use_ladder_logic


@dataclass(frozen=True)
class WheelSettings:
    """The [wheel] table."""

    radius_m: float = 0.1
    gear_ratio: float = 20.0  # motor turns per wheel turn


@dataclass(frozen=True)
class MyConfig:
    """The config file: one table per field."""

    traction: ModbusDriveSettings  # [traction]: the VFD (required)
    wheel: WheelSettings = field(default_factory=WheelSettings)  # [wheel]: optional


class MyCart(CartDefinition):
    speed_cmd = upper_io(0.0, minimum=-2.0, maximum=2.0, unit="m/s")  # from above
    reset_faults = upper_io(False)  # a rising edge: the operator's restart after a stop
    speed = lower_io(0.0, unit="m/s")  # from the hardware
    stop_reason = monitor("")  # shown only

    drive: ModbusDrive | None = None  # None until init() made it

    @classmethod
    def check_config(cls, config: Mapping[str, Any], source: str) -> MyConfig:
        """`ladder check`, `ladder bench` and `ladder run` call this before init()."""
        return read_cart_config(MyConfig, config, source)

    def init(self) -> None:  # open the hardware; may block
        self.settings = self.check_config(self.config, "config")
        self.drive = ModbusDrive(self.settings.traction)
        self.drive.open()

    def shutdown(self) -> None:  # called once, also after a failed init()
        stop_and_close([self.drive], who="my_cart")

    def diagnostics(self) -> dict[str, dict[str, Any]]:  # dashboard and /metrics
        return {} if self.drive is None else {self.drive.name: drive_diagnostics(self.drive)}

    @use_ladder_logic(interval_ms=20)
    class Control(LadderLogic["MyCart"]):
        def __init__(self) -> None:
            self.protective_stop = ProtectiveStop()  # no restart without a person (below)

        def operation(self, iteration: int) -> None:
            cart = self.cart
            drive = cart.drive
            wheel = cart.settings.wheel
            drive.read()  # 1. take in feedback (never waits)
            causes = [f"drive {drive.state.value}"] if drive.state in LOST_STATES else []  # 2. decide
            self.switcher_trigger(cart.reset_faults, drive.reset_fault)
            cart.stop_reason = self.protective_stop.update(causes, True, cart.reset_faults, self.now_ms)
            if drive.state is DriveState.FAULT:
                drive.disable()
            else:
                drive.enable()
            speed = 0.0 if cart.stop_reason else cart.speed_cmd
            drive.set_velocity(wheel_mps_to_motor_rpm(speed, wheel.radius_m, wheel.gear_ratio))
            drive.write()  # 3. send this tick's commands (never waits)
            cart.speed = motor_rpm_to_wheel_mps(drive.actual_velocity, wheel.radius_m, wheel.gear_ratio)
