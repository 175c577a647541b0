"""A differential-drive cart: two CiA 402 wheel drives and a CANopen BMS on one CAN bus.

The reference cart of the plugin guide (``docs/plugin-guide.md``). Configs:
``carts/configs/diff_drive.real.toml`` (a cart controller on ``can0``) and
``carts/configs/diff_drive.bench.toml`` (the same cart on simulated drives, ``ladder bench``).

Loops:

- ``Control`` (50 Hz): the linear/angular velocity command (upper IO) becomes two wheel speeds,
  limited in speed and acceleration, sent to the drives; the wheels' actual speeds become the
  estimated velocity (lower IO). A ``daemon_val`` per wheel stops the cart and toasts when a
  wheel stops following its command; a drive that is lost (offline) or faulted stops the cart.
  Those are protective stops: once the cause is gone the cart stays at zero until
  ``reset_faults`` rises or ``enabled`` goes off and on (``carts.common.ProtectiveStop``).
- ``Battery`` (5 Hz): state of charge and voltage; below ``low_battery_percent`` for
  ``low_battery_delay_ms`` the cart is limited to a crawl until the charge is back above
  ``battery_recovered_percent`` (hysteresis).
- ``Diagnostics`` (1 Hz): drive states, bus error counters and heartbeat health as monitor
  fields; a toast when the health changes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from collections.abc import Mapping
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
from carts.config import read_cart_config
from drivers.base import DriveState
from drivers.config import Range
from drivers.canopen import (
    CanOpenBattery,
    CanOpenBatterySettings,
    CanOpenNetwork,
    CanOpenNetworkSettings,
    Cia402Drive,
    Cia402DriveSettings,
    check_node_ids,
)
from ladder import CartDefinition, LadderLogic, lower_io, monitor, upper_io, use_ladder_logic

logger = logging.getLogger("ladder.carts.diff_drive")


@dataclass(frozen=True)
class DiffDriveSettings:
    """The cart's geometry, limits and behaviour (the ``[cart]`` table)."""

    wheel_radius_m: float = 0.08
    track_width_m: float = 0.45  # distance between the two wheels' contact points
    gear_ratio: float = 10.0  # motor turns per wheel turn
    left_direction: int = 1  # +1 or -1: which way the motor turns for forward travel
    right_direction: int = -1  # mirrored mounting: the right motor turns the other way
    max_linear_mps: float = 1.2
    max_angular_radps: float = 2.0
    max_wheel_acceleration_mps2: float = 0.8
    follow_tolerance_mps: float = 0.1  # a wheel further than this from its command ...
    follow_timeout_ms: float = 500.0  # ... for this long trips the follow watch
    low_battery_percent: float = 20.0
    battery_recovered_percent: float = 30.0
    low_battery_delay_ms: float = 2000.0
    low_battery_speed_factor: float = 0.25  # share of the speed limits left on a low battery

    RANGES: ClassVar[dict[str, Range]] = {
        "low_battery_delay_ms": Range(0, 3_600_000),
        "low_battery_speed_factor": Range(0, 1),
    }

    def validate(self) -> None:
        for key in ("wheel_radius_m", "track_width_m", "gear_ratio", "max_linear_mps",
                    "max_angular_radps", "max_wheel_acceleration_mps2", "follow_tolerance_mps",
                    "follow_timeout_ms"):
            if getattr(self, key) <= 0:
                raise _setting_error(key, f"must be positive, got {getattr(self, key)!r}")
        for key in ("left_direction", "right_direction"):
            if getattr(self, key) not in (1, -1):
                raise _setting_error(key, f"must be 1 or -1, got {getattr(self, key)!r}")
        if not 0 <= self.low_battery_percent < self.battery_recovered_percent <= 100:
            raise _setting_error(
                "battery_recovered_percent",
                f"must be above low_battery_percent ({self.low_battery_percent}) and at most 100, "
                f"got {self.battery_recovered_percent!r}",
            )


def _setting_error(key: str, message: str) -> ValueError:
    error = ValueError(message)
    error.key = key  # type: ignore[attr-defined]  # named in the ConfigError
    return error


@dataclass(frozen=True)
class DiffDriveConfig:
    """The whole config file of a differential-drive cart: one table per concern."""

    left: Cia402DriveSettings  # [left]: the left wheel's drive
    right: Cia402DriveSettings  # [right]: the right wheel's drive
    cart: DiffDriveSettings = field(default_factory=DiffDriveSettings)
    can: CanOpenNetworkSettings = field(default_factory=CanOpenNetworkSettings)
    battery: CanOpenBatterySettings | None = None  # [battery]: the BMS; absent: no battery loop data


class DiffDriveCart(CartDefinition):
    """Two-wheel differential drive on CANopen: velocity command in, estimated velocity out."""

    @classmethod
    def check_config(cls, config: Mapping[str, Any], source: str) -> DiffDriveConfig:
        """The config read and checked; a ConfigError naming ``source``, table, key and value."""
        settings = read_cart_config(DiffDriveConfig, config, source)
        nodes = {"left": settings.left.node_id, "right": settings.right.node_id}
        if settings.battery is not None:
            nodes["battery"] = settings.battery.node_id
        check_node_ids(settings.can, nodes, source)
        return settings

    linear_velocity_cmd = upper_io(0.0, minimum=-2.0, maximum=2.0, unit="m/s",
                                   description="commanded forward speed")
    angular_velocity_cmd = upper_io(0.0, minimum=-3.0, maximum=3.0, unit="rad/s",
                                    description="commanded turn rate, counter-clockwise positive")
    enabled = upper_io(True, description="drives powered; false disables both")
    reset_faults = upper_io(False, description="a rising edge resets faulted drives")

    linear_velocity = lower_io(0.0, unit="m/s", description="estimated from the wheels")
    angular_velocity = lower_io(0.0, unit="rad/s", description="estimated from the wheels")
    left_wheel_mps = lower_io(0.0, unit="m/s")
    right_wheel_mps = lower_io(0.0, unit="m/s")
    state_of_charge = lower_io(0.0, unit="%")
    battery_voltage = lower_io(0.0, unit="V")

    stop_reason = monitor("", description="why the cart is held at zero, empty when driving")
    low_battery = monitor(False)
    drive_states = monitor("", description="left/right drive state")
    bus_send_errors = monitor(0)
    heartbeats_healthy = monitor(False, description="every node heard within its timeout")

    def init(self) -> None:
        self.network: CanOpenNetwork | None = None
        self.left: Cia402Drive | None = None
        self.right: Cia402Drive | None = None
        self.battery: CanOpenBattery | None = None
        self.settings = self.check_config(self.config, "config")
        self.geometry = self.settings.cart
        self.network = CanOpenNetwork(self.settings.can)
        self.network.open()
        self.left = Cia402Drive(self.network, self.settings.left)
        self.right = Cia402Drive(self.network, self.settings.right)
        self.left.open()
        self.right.open()
        if self.settings.battery is not None:
            self.battery = CanOpenBattery(self.network, self.settings.battery)
            self.battery.open()
        # Written by the Control loop, read by the others: single assignments of floats and
        # strings, so no lock is needed for a consistent value.
        self.wheel_commands_mps = (0.0, 0.0)

    def shutdown(self) -> None:
        stop_and_close(
            [getattr(self, "left", None), getattr(self, "right", None)],
            [getattr(self, "battery", None)],
            [getattr(self, "network", None)],
            who="diff_drive",
        )

    def diagnostics(self) -> dict[str, dict[str, Any]]:
        devices: dict[str, dict[str, Any]] = {}
        for drive in (getattr(self, "left", None), getattr(self, "right", None)):
            if drive is not None:
                devices[drive.name] = drive_diagnostics(drive)
        battery = getattr(self, "battery", None)
        if battery is not None:
            devices[battery.name] = battery_diagnostics(battery)
        network = getattr(self, "network", None)
        if network is not None:
            bus = dict(network.diagnostics())
            bus["state"] = "open" if bus.get("open") else "closed"
            devices[f"can {network.description}"] = bus
        return devices

    def wheel_targets_mps(self) -> tuple[float, float]:
        """The commanded wheel speeds (left, right) for the velocity command, within the limits."""
        geometry = self.geometry
        factor = geometry.low_battery_speed_factor if self.low_battery else 1.0
        linear = clamp(self.linear_velocity_cmd, geometry.max_linear_mps * factor)
        angular = clamp(self.angular_velocity_cmd, geometry.max_angular_radps * factor)
        half_track = geometry.track_width_m / 2.0
        return linear - angular * half_track, linear + angular * half_track

    @use_ladder_logic(interval_ms=20)
    class Control(LadderLogic["DiffDriveCart"]):
        def __init__(self) -> None:
            self.commands_mps = [0.0, 0.0]  # the ramped wheel commands, kept across ticks
            self.last_tick_ms: float | None = None
            self.follow_tripped: dict[str, bool] = {}
            self.protective_stop = ProtectiveStop()

        def operation(self, iteration: int) -> None:
            cart = self.cart
            geometry = cart.geometry
            drives = (cart.left, cart.right)
            directions = (geometry.left_direction, geometry.right_direction)
            for drive in drives:
                drive.read()
            if iteration == 0:
                self.commands_mps = [0.0, 0.0]
                self.last_tick_ms = None
                self.follow_tripped = {}
            elapsed_s = 0.0 if self.last_tick_ms is None else (self.now_ms - self.last_tick_ms) / 1000.0
            self.last_tick_ms = self.now_ms

            actual_mps = [
                direction * motor_rpm_to_wheel_mps(drive.actual_velocity, geometry.wheel_radius_m,
                                                   geometry.gear_ratio)
                for drive, direction in zip(drives, directions)
            ]

            lost = [drive.name for drive in self.lost_drives(drives)]
            self.trigger_if_changed(lambda: tuple(lost), self.on_lost_changed)
            toast_fault_texts(self, drives)  # STO active: drive cannot enable, ...
            self.switcher_trigger(cart.reset_faults, lambda: [d.reset_fault() for d in drives])
            tripped = [name for name, is_tripped in self.follow_tripped.items() if is_tripped]
            causes = []
            if lost:
                causes.append("drive lost: " + ", ".join(
                    f"{drive.name} {drive.state.value}" for drive in drives if drive.name in lost))
            if tripped:
                causes.append("not following: " + ", ".join(tripped))
            stop = self.protective_stop
            reason = stop.update(causes, cart.enabled, cart.reset_faults, self.now_ms)
            toast_protective_stop(self, stop)
            cart.stop_reason = reason

            targets = cart.wheel_targets_mps() if not reason else (0.0, 0.0)
            max_step = geometry.max_wheel_acceleration_mps2 * elapsed_s
            if reason:
                # Stopping: let the drives brake on their own ramps rather than our slower one.
                self.commands_mps = [0.0, 0.0]
            else:
                self.commands_mps = [ramp(current, target, max_step)
                                     for current, target in zip(self.commands_mps, targets)]
            cart.wheel_commands_mps = (self.commands_mps[0], self.commands_mps[1])

            for drive, direction, command, actual in zip(drives, directions, self.commands_mps, actual_mps):
                if cart.enabled and drive.state is not DriveState.FAULT:
                    drive.enable()
                else:
                    drive.disable()
                drive.set_velocity(direction * wheel_mps_to_motor_rpm(
                    command, geometry.wheel_radius_m, geometry.gear_ratio))
                # Judged only while the drive is enabled: otherwise it is not meant to follow.
                expected = command if drive.state is DriveState.ENABLED else actual
                self.daemon_val(
                    expected, actual, geometry.follow_tolerance_mps, geometry.follow_timeout_ms,
                    lambda agree, name=drive.name: self.on_follow(name, agree),
                    key=drive.name,
                )
                drive.write()
            cart.network.send_sync()

            # A wheel whose drive is offline has no speed reading: unknown (None), not zero.
            left_mps, right_mps = (None if drive.state is DriveState.OFFLINE else mps
                                   for drive, mps in zip(drives, actual_mps))
            cart.left_wheel_mps, cart.right_wheel_mps = left_mps, right_mps
            if left_mps is None or right_mps is None:
                cart.linear_velocity = cart.angular_velocity = None
            else:
                cart.linear_velocity = (left_mps + right_mps) / 2.0
                cart.angular_velocity = (right_mps - left_mps) / geometry.track_width_m

        def lost_drives(self, drives: tuple[Cia402Drive, ...]) -> list[Cia402Drive]:
            """The drives not doing what the cart asks (offline or faulted): the cart stops for them."""
            return [drive for drive in drives if drive.state in LOST_STATES]

        def on_follow(self, name: str, agree: bool) -> None:
            self.follow_tripped[name] = not agree
            if agree:
                self.cart.toast(f"wheel {name} follows again")
            else:
                self.cart.toast(f"wheel {name} does not follow its command: cart stopped",
                                level="warning")

        def on_lost_changed(self, lost: tuple[str, ...]) -> None:
            if lost:
                self.cart.toast(f"drive lost ({', '.join(lost)}): cart stopped", level="error")
            else:
                self.cart.toast("all drives back")

    @use_ladder_logic(interval_ms=200)
    class Battery(LadderLogic["DiffDriveCart"]):
        def operation(self, iteration: int) -> None:
            watch_battery(
                self, self.cart.battery, self.cart.geometry,
                low_toast="battery low ({state_of_charge:.0f} %): speed limited",
                recovered_toast="battery recovered ({state_of_charge:.0f} %): full speed",
            )

    @use_ladder_logic(interval_ms=1000)
    class Diagnostics(LadderLogic["DiffDriveCart"]):
        def operation(self, iteration: int) -> None:
            cart = self.cart
            drives = (cart.left, cart.right)
            cart.drive_states = " ".join(f"{drive.name}={drive.state.value}" for drive in drives)
            cart.bus_send_errors = cart.network.diagnostics()["send_errors"]
            healthy = all(
                (age := drive.diagnostics()["heartbeat_age_s"]) is not None
                and age <= drive.settings.heartbeat_timeout_s
                for drive in drives
            )
            cart.heartbeats_healthy = healthy
            self.trigger_if_changed(
                lambda: healthy,
                lambda now_healthy: cart.toast(
                    "heartbeats healthy again" if now_healthy else "a drive's heartbeat is late",
                    level="info" if now_healthy else "warning",
                ),
            )
