"""Small pieces the reference carts share: ramps, speed conversions, the battery watch, a safe
shutdown."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Protocol

from drivers.base import Battery, Drive, DriveState
from ladder import LadderLogic

logger = logging.getLogger("ladder.carts")

#: Drive states in which the drive is not doing what the cart asks.
LOST_STATES = (DriveState.OFFLINE, DriveState.FAULT)


def ramp(current: float, target: float, max_step: float) -> float:
    """``current`` moved toward ``target`` by at most ``max_step`` (an acceleration limit)."""
    return current + max(-max_step, min(max_step, target - current))


def clamp(value: float, limit: float) -> float:
    """``value`` limited to ``[-limit, limit]``."""
    return max(-limit, min(limit, value))


def wheel_mps_to_motor_rpm(speed_mps: float, wheel_radius_m: float, gear_ratio: float) -> float:
    """Motor shaft rpm for a wheel rim speed, through the gearbox."""
    return speed_mps / (2.0 * math.pi * wheel_radius_m) * 60.0 * gear_ratio


def motor_rpm_to_wheel_mps(rpm: float, wheel_radius_m: float, gear_ratio: float) -> float:
    """Wheel rim speed for a motor shaft rpm, through the gearbox."""
    return rpm / gear_ratio / 60.0 * 2.0 * math.pi * wheel_radius_m


class BatteryLimits(Protocol):
    """The low-battery settings a cart's settings table carries."""

    low_battery_percent: float
    battery_recovered_percent: float
    low_battery_delay_ms: float


#: What :func:`watch_battery` toasts unless the cart says otherwise; ``{state_of_charge}`` is
#: the charge in percent.
LOW_BATTERY_TOAST = "battery low ({state_of_charge:.0f} %)"
BATTERY_RECOVERED_TOAST = "battery recovered ({state_of_charge:.0f} %)"


def watch_battery(
    loop: LadderLogic[Any],
    battery: Battery | None,
    limits: BatteryLimits,
    *,
    low_toast: str = LOW_BATTERY_TOAST,
    recovered_toast: str = BATTERY_RECOVERED_TOAST,
    on_change: Callable[[bool], Any] | None = None,
) -> None:
    """One tick of a cart's battery loop: read the pack, publish it, and keep ``low_battery``.

    The cart (``loop.cart``) has the fields ``state_of_charge``, ``battery_voltage`` and
    ``low_battery``. Low once below ``low_battery_percent`` for ``low_battery_delay_ms``; cleared
    only at ``battery_recovered_percent`` (hysteresis). When it becomes low, ``low_toast`` is
    toasted (a warning) and ``on_change(True)`` called; when it recovers, ``recovered_toast`` and
    ``on_change(False)``. The texts are ``str.format`` templates of ``state_of_charge`` (percent):
    say there what the cart does about it ("speed limited"), since only the cart knows. A
    battery silent for 2 s is toasted, once per outage; while it is not reporting its charge and
    voltage are unknown (None), and ``low_battery`` stays as it was. Helper state is the loop's
    own, so several carts may share this function.
    """
    cart = loop.cart
    if battery is None:
        return
    battery.read()
    # Called every tick, so the watch re-arms when the battery reports again.
    loop.trigger_once(
        not battery.online, 2000, lambda: cart.toast("battery not reporting", level="warning")
    )
    if not battery.online:
        cart.state_of_charge = cart.battery_voltage = None  # unknown is not zero
        return
    cart.state_of_charge = battery.state_of_charge
    cart.battery_voltage = battery.voltage
    low_now = loop.mod_signal(
        lambda: cart.state_of_charge < limits.low_battery_percent, limits.low_battery_delay_ms, 0
    )
    if low_now and not cart.low_battery:
        cart.low_battery = True
        cart.toast(low_toast.format(state_of_charge=cart.state_of_charge), level="warning")
        if on_change is not None:
            on_change(True)
    elif cart.low_battery and cart.state_of_charge >= limits.battery_recovered_percent:
        cart.low_battery = False
        cart.toast(recovered_toast.format(state_of_charge=cart.state_of_charge))
        if on_change is not None:
            on_change(False)


#: How long after a rising edge of ``reset_faults`` the causes it reset may take to go (a drive
#: leaving FAULT, a CANopen drive held after another master's STOP being set up again).
RESET_WINDOW_MS = 2000.0


class ProtectiveStop:
    """The restart rule of machine safety (IEC 60204-1's restart after a stop, ISO 3691-4 for
    driverless trucks): a protective stop ends only with a deliberate action once its cause is gone.

    Causes are what makes the cart stop for its own safety: a lost or faulted drive, STO, a wheel
    that does not follow. Limits that lift with their cause (the low-battery speed limit, a stale
    command) are not causes. Each tick the cart calls :meth:`update` with the causes present now;
    it answers why the cart is held at zero ("" when it may drive):

    - ``"disabled"`` while ``enabled`` is false;
    - the causes, while any is present;
    - once they are all gone, ``"waiting for reset_faults after: <the first cause>"``, until a
      rising edge of ``reset_faults`` or ``enabled`` switched off and on again. An edge clears the
      stop when every cause is gone at it or within ``reset_window_ms`` after it (the time the
      reset it sent to the drives takes to act).
    """

    def __init__(self, reset_window_ms: float = RESET_WINDOW_MS) -> None:
        self.reset_window_ms = reset_window_ms
        #: The first cause of the stop in force; None when there is none.
        self.latched_by: str | None = None
        self._causes: list[str] = []
        self._reset_level = False
        self._reset_until_ms: float | None = None  # an edge came while a stop was in force

    @property
    def waiting_for_reset(self) -> bool:
        """The causes are gone and the stop waits for the deliberate action."""
        return self.latched_by is not None and not self._causes

    def update(self, causes: Sequence[str], enabled: bool, reset_faults: bool, now_ms: float) -> str:
        """This tick's verdict (see the class docstring); ``now_ms`` is the loop's clock."""
        self._causes = list(causes)
        if self._causes and self.latched_by is None:
            self.latched_by = self._causes[0]  # a new stop: no earlier edge counts for it
            self._reset_until_ms = None
        if reset_faults and not self._reset_level and self.latched_by is not None:
            self._reset_until_ms = now_ms + self.reset_window_ms
        self._reset_level = reset_faults
        if self._causes:
            return "disabled" if not enabled else "; ".join(self._causes)
        if self.latched_by is not None and (
            not enabled or (self._reset_until_ms is not None and now_ms <= self._reset_until_ms)
        ):
            self.latched_by = None  # a reset after the cause, or enabled off (and, later, on)
        if self._reset_until_ms is not None and now_ms > self._reset_until_ms:
            self._reset_until_ms = None
        if not enabled:
            return "disabled"
        if self.latched_by is not None:
            return f"waiting for reset_faults after: {self.latched_by}"
        return ""


def toast_protective_stop(loop: LadderLogic[Any], stop: ProtectiveStop) -> None:
    """Toasts the course of ``stop`` from a loop's tick: a warning once its causes are gone and it
    waits for the deliberate action, and "reset: driving on" when that ends it on an enabled cart."""
    cart = loop.cart

    def on_waiting_for_reset(waiting: bool) -> None:
        if waiting:
            cart.toast(f"cause gone ({stop.latched_by}): held at zero until reset_faults rises "
                       "(or enabled goes off and on)", level="warning")

    def on_stop_ended(ended: bool) -> None:
        if ended and cart.enabled:
            cart.toast("reset: driving on")

    loop.trigger_if_changed(lambda: stop.waiting_for_reset, on_waiting_for_reset)
    loop.trigger_if_changed(lambda: stop.latched_by is None, on_stop_ended)


def toast_fault_texts(loop: LadderLogic[Any], drives: Iterable[Drive]) -> None:
    """Toasts, from a loop's tick, what each drive's fault says when it changes (an error):
    "STO active: drive cannot enable", a fault code's text, ..."""
    cart = loop.cart

    def on_fault_text(text: str) -> None:
        if text:
            cart.toast(text, level="error")

    for drive in drives:
        loop.trigger_if_changed(lambda drive=drive: drive.fault.text if drive.fault else "",
                                on_fault_text, key=("fault text", drive.name))


def stop_and_close(
    drives: Sequence[Drive | None],
    batteries: Iterable[Battery | None] = (),
    links: Iterable[Any] = (),
    who: str = "cart",
) -> None:
    """Command every drive disabled at zero, close drives, then batteries, then links.

    Works for a drive in any operating mode: each is asked to ``disable()`` first (which alone
    leaves it safe), then :meth:`~drivers.base.Drive.disable_and_zero` zeroes whatever commands
    its mode has (velocity, torque, a pending target position). Each driver's ``close()`` is
    bounded in time by the driver; a failure of one device is logged and the others are still
    closed. ``None`` entries (devices never created because ``init()`` failed early) are
    skipped, so this is safe on a half-initialised cart.
    """
    started = time.monotonic()
    for drive in drives:
        if drive is None:
            continue
        name = getattr(drive, "name", drive)
        try:
            drive.disable()
        except Exception:  # noqa: BLE001 - keep going: the next drive must still be stopped
            logger.exception("%s: could not command %s disabled", who, name)
        try:
            drive.disable_and_zero()
        except Exception:  # noqa: BLE001 - disable() above was asked for already
            logger.exception("%s: could not command %s to zero", who, name)
    for device in [*drives, *batteries, *links]:
        if device is None:
            continue
        try:
            device.close()
        except Exception:  # noqa: BLE001 - the remaining devices must still be closed
            logger.exception("%s: closing %s failed", who, getattr(device, "name", device))
    logger.info("%s: drives stopped and links closed in %.2f s", who, time.monotonic() - started)


def drive_diagnostics(drive: Drive) -> dict[str, Any]:
    """A drive's diagnostics with its ``state`` always present."""
    values = dict(drive.diagnostics())
    values.setdefault("state", drive.state.value)
    return values


def battery_diagnostics(battery: Battery) -> dict[str, Any]:
    """A battery's diagnostics with a ``state`` (online / offline) and its measurements."""
    values = dict(battery.diagnostics())
    values.setdefault("state", "online" if battery.online else "offline")
    values.setdefault("state_of_charge", battery.state_of_charge if battery.online else None)
    values.setdefault("voltage", battery.voltage if battery.online else None)
    return values
