"""The contract's skeleton cart, on a simulated in-process motor and battery.

It needs no bus: a first-order motor model stands in for the drive, so it shows the runtime on
any machine. Three loops: control at 50 Hz, battery/telemetry at 5 Hz, diagnostics at 1 Hz.
"""

from __future__ import annotations

import threading
import time

from ladder import CartDefinition, LadderLogic, lower_io, monitor, upper_io, use_ladder_logic


class SimulatedMotor:
    """A motor whose speed follows the command with a time constant and an acceleration limit."""

    def __init__(self, time_constant_s: float = 0.2, max_acceleration: float = 2.0) -> None:
        self.time_constant_s = time_constant_s
        self.max_acceleration = max_acceleration
        self._command = 0.0
        self._speed = 0.0
        self._last = time.monotonic()
        self._lock = threading.Lock()
        self.current_a = 0.0

    def write(self, command: float) -> None:
        with self._lock:
            self._advance()
            self._command = command

    def read(self) -> float:
        with self._lock:
            self._advance()
            return self._speed

    def _advance(self) -> None:
        now = time.monotonic()
        elapsed = now - self._last
        self._last = now
        wanted = (self._command - self._speed) * min(1.0, elapsed / self.time_constant_s)
        limit = self.max_acceleration * elapsed
        self._speed += max(-limit, min(limit, wanted))
        self.current_a = 2.0 + 8.0 * abs(self._speed)


class ExampleCart(CartDefinition):
    """Speed command in, estimated speed out; battery state of charge drained by the motor."""

    v_cmd = upper_io(0.5, minimum=-2.0, maximum=2.0, unit="m/s", description="commanded speed")
    v_est = lower_io(0.0, unit="m/s", description="measured speed")
    state_of_charge = lower_io(100.0, unit="%")
    low_battery = monitor(False)
    control_ticks = monitor(0)

    def init(self) -> None:
        self.motor = SimulatedMotor()
        self.capacity_ah = float(self.config.get("capacity_ah", 0.05))
        self.charge_ah = self.capacity_ah

    def shutdown(self) -> None:
        motor = getattr(self, "motor", None)
        if motor is not None:
            motor.write(0.0)

    @use_ladder_logic(interval_ms=20)
    class Control(LadderLogic["ExampleCart"]):
        def operation(self, iteration: int) -> None:
            cart = self.cart
            cart.motor.write(0.0 if cart.low_battery else cart.v_cmd)
            cart.v_est = cart.motor.read()
            cart.control_ticks = iteration

    @use_ladder_logic(interval_ms=200)
    class Battery(LadderLogic["ExampleCart"]):
        def operation(self, iteration: int) -> None:
            cart = self.cart
            cart.charge_ah = max(0.0, cart.charge_ah - cart.motor.current_a * 0.2 / 3600.0)
            cart.state_of_charge = 100.0 * cart.charge_ah / cart.capacity_ah
            # low below 20 % for a second, cleared above 30 %: hysteresis with the helpers
            if self.mod_signal(lambda: cart.state_of_charge < 20.0, 1000, 0):
                if not cart.low_battery:
                    cart.low_battery = True
                    cart.toast("battery low: stopping")
            elif cart.state_of_charge > 30.0:
                cart.low_battery = False

    @use_ladder_logic(interval_ms=1000)
    class Diagnostics(LadderLogic["ExampleCart"]):
        def operation(self, iteration: int) -> None:
            self.daemon_val(
                self.cart.v_cmd,
                self.cart.v_est,
                0.2,
                3000,
                lambda agree: self.cart.toast("speed follows again" if agree else "speed not following"),
            )
