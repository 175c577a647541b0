"""A lift: one CiA 402 hoist drive in profile position mode, and a BMS read over Modbus.

Configs beside it: configs/lift.real.toml (a controller on can0) and configs/lift.bench.toml
(simulated hoist and BMS). Run it: ladder bench docs/examples/lift/lift.py:LiftCart
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from carts.common import (
    LOST_STATES,
    ProtectiveStop,
    battery_diagnostics,
    drive_diagnostics,
    stop_and_close,
    watch_battery,
)
from carts.config import read_cart_config
from drivers.base import Battery, Drive, DriveState
from drivers.canopen import CanOpenNetwork, CanOpenNetworkSettings, Cia402Drive, Cia402DriveSettings, Cia402Mode
from drivers.config import ConfigError, Range
from drivers.modbus import ModbusBattery, ModbusBatterySettings
from ladder import CartDefinition, LadderLogic, lower_io, monitor, upper_io, use_ladder_logic


class SettingError(ValueError):
    """A bad value in a settings table; ``key`` names the key in the error shown to the user."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key


@dataclass(frozen=True)
class LiftSettings:
    """The shaft and the battery limits: the [lift] table."""

    floor_heights_m: tuple[float, ...] = (0.0, 3.0, 6.0)  # floor 0 first, rising
    low_battery_percent: float = 20.0
    battery_recovered_percent: float = 30.0
    low_battery_delay_ms: float = 2000.0

    RANGES: ClassVar[dict[str, Range]] = {
        "low_battery_percent": Range(0, 100),
        "battery_recovered_percent": Range(0, 100),
        "low_battery_delay_ms": Range(0, 3_600_000),
    }

    def validate(self) -> None:
        heights = list(self.floor_heights_m)
        if not heights or any(upper <= lower for lower, upper in zip(heights, heights[1:])):
            raise SettingError("floor_heights_m", f"must be one height or more, rising, got {heights}")
        if self.battery_recovered_percent <= self.low_battery_percent:
            raise SettingError("battery_recovered_percent", "must be above low_battery_percent")


@dataclass(frozen=True)
class LiftConfig:
    """The config file: one table per field."""

    hoist: Cia402DriveSettings  # [hoist]: the drive in profile position mode, with its [hoist.units]
    lift: LiftSettings = field(default_factory=LiftSettings)
    can: CanOpenNetworkSettings = field(default_factory=CanOpenNetworkSettings)
    battery: ModbusBatterySettings | None = None  # [battery]: the BMS; absent: no battery data


class LiftCart(CartDefinition):
    """Floor command in; the floor the car stands at, its height and the battery out."""

    floor_cmd = upper_io(0, minimum=0, maximum=99, description="the floor to go to; 0 is the ground")
    enabled = upper_io(True, description="hoist powered; false disables it")
    reset_faults = upper_io(False, description="a rising edge resets a faulted hoist")

    floor = lower_io(-1, description="the floor the car stands at; -1 while moving or stopped between")
    height_m = lower_io(0.0, unit="m")
    state_of_charge = lower_io(0.0, unit="%")
    battery_voltage = lower_io(0.0, unit="V")

    stop_reason = monitor("", description="why the car does not move, empty when it may")
    low_battery = monitor(False)
    hoist_state = monitor("")

    network: CanOpenNetwork | None = None  # None until init() made it, and in stepped tests
    hoist: Drive | None = None  # in profile position mode: a Cia402Drive, or a ModelDrive in tests
    battery: Battery | None = None

    @classmethod
    def check_config(cls, config: Mapping[str, Any], source: str) -> LiftConfig:
        """The config read and checked; a ConfigError naming ``source``, table, key and value."""
        settings = read_cart_config(LiftConfig, config, source)
        hoist = settings.hoist
        if hoist.cia402_mode is not Cia402Mode.PROFILE_POSITION:  # the mode that has target_reached
            raise ConfigError(f"{source}: hoist", "mode_of_operation", "must be 'position' (1, profile "
                              f"position) for a lift, got {hoist.mode_of_operation!r}")
        if hoist.units.counts_per_revolution is None:
            raise ConfigError(f"{source}: hoist.units", "counts_per_revolution",
                              "is needed: the hoist's position units a motor turn")
        if hoist.units.metres_per_radian is None:
            raise ConfigError(f"{source}: hoist.units", "lead_m_per_revolution",
                              "is needed: the metres of rope the drum winds a turn (or its wheel_radius_m)")
        return settings

    def init(self) -> None:
        self.settings = self.check_config(self.config, "config")
        self.open_devices()

    def open_devices(self) -> None:
        """Open the bus, the hoist and the BMS (a stepped test puts models here instead)."""
        self.network = CanOpenNetwork(self.settings.can)
        self.network.open()
        self.hoist = Cia402Drive(self.network, self.settings.hoist)
        self.hoist.open()
        if self.settings.battery is not None:
            self.battery = ModbusBattery(self.settings.battery)
            self.battery.open()

    def shutdown(self) -> None:
        stop_and_close([self.hoist], [self.battery], [self.network], who="lift")

    def diagnostics(self) -> dict[str, dict[str, Any]]:
        devices = {}
        if self.hoist is not None:
            devices[self.hoist.name] = drive_diagnostics(self.hoist)
        if self.battery is not None:
            devices[self.battery.name] = battery_diagnostics(self.battery)
        return devices

    @use_ladder_logic(interval_ms=20)
    class Control(LadderLogic["LiftCart"]):
        def __init__(self) -> None:
            self.sent_target_m: float | None = None  # the target height last handed to the hoist
            self.sent_floor = -1  # the floor of that target
            self.protective_stop = ProtectiveStop()  # a lost or faulted hoist: restart by reset only

        def operation(self, iteration: int) -> None:
            cart = self.cart
            hoist = cart.hoist
            lift = cart.settings.lift
            hoist.read()
            if iteration == 0:
                self.sent_target_m = None
                self.sent_floor = -1
            state = hoist.state
            cart.hoist_state = state.value
            cart.height_m = hoist.actual_position_m
            self.trigger_if_changed(lambda: state in LOST_STATES, self.on_lost_changed)
            self.switcher_trigger(cart.reset_faults, hoist.reset_fault)

            wanted_floor = 0 if cart.low_battery else cart.floor_cmd
            causes = []
            if state in LOST_STATES:
                causes.append(f"hoist {state.value}" + (f": {hoist.fault.text}" if hoist.fault else ""))
            reason = self.protective_stop.update(causes, cart.enabled, cart.reset_faults, self.now_ms)
            if not reason and wanted_floor >= len(lift.floor_heights_m):  # lifts with its cause
                reason = f"no floor {wanted_floor} (floors 0..{len(lift.floor_heights_m) - 1})"
            cart.stop_reason = reason

            if cart.enabled and state is not DriveState.FAULT:
                hoist.enable()
            else:
                hoist.disable()
            if state is not DriveState.ENABLED:
                # Not following now; a lost drive even forgets its target. Send it again once
                # the hoist is enabled (after a plain disable that repeats it: harmless).
                self.sent_target_m = None
            elif not reason:
                target_m = lift.floor_heights_m[wanted_floor]
                if target_m != self.sent_target_m:  # on a change only: each call starts a new move
                    hoist.set_target_position_m(target_m)
                    self.sent_target_m = target_m
                    self.sent_floor = wanted_floor
            arrived = self.sent_target_m is not None and hoist.target_reached
            cart.floor = self.sent_floor if arrived else -1
            self.trigger_if_changed(lambda: cart.floor, self.on_floor_changed)
            hoist.write()
            if cart.network is not None:
                cart.network.send_sync()  # once per tick for every node on the bus

        def on_lost_changed(self, lost: bool) -> None:
            hoist = self.cart.hoist
            if lost:
                self.cart.toast(f"hoist {hoist.state.value}: lift stopped", level="error")
            else:
                self.cart.toast("hoist back: reset_faults to move on")

        def on_floor_changed(self, floor: int) -> None:
            if floor >= 0:
                self.cart.toast(f"at floor {floor}")

    @use_ladder_logic(interval_ms=200)
    class Battery(LadderLogic["LiftCart"]):
        def operation(self, iteration: int) -> None:
            watch_battery(
                self, self.cart.battery, self.cart.settings.lift,
                low_toast="battery low ({state_of_charge:.0f} %): the lift goes down to floor 0",
                recovered_toast="battery recovered ({state_of_charge:.0f} %): floor commands taken again",
            )
