"""A cart for the dashboard's tests: a 50 Hz control loop on a simulated wheel, a fault switch.

Setting ``inject_fault`` makes the next control tick raise once ("Ladder broken: injected
fault"); the loop restarts 200 ms later. With config ``{"diagnostics_fail": True}`` the cart's
``diagnostics()`` raises.
"""

from __future__ import annotations

import threading

from ladder import CartDefinition, LadderLogic, lower_io, monitor, upper_io, use_ladder_logic


class DashboardCart(CartDefinition):
    v_cmd = upper_io(0.0, minimum=-1.5, maximum=1.5, unit="m/s", description="commanded speed")
    enabled = upper_io(True, description="drive enabled")
    inject_fault = upper_io(False, description="make the control loop raise once")
    gear = upper_io(1, minimum=1, maximum=3, description="gear (an int field)")
    v_est = lower_io(0.0, unit="m/s", description="measured wheel speed")
    control_ticks = monitor(0)

    def init(self) -> None:
        self.speed = 0.0
        self.diagnostics_threads: set[str] = set()

    def diagnostics(self) -> dict[str, dict[str, object]]:
        self.diagnostics_threads.add(threading.current_thread().name)
        if self.config.get("diagnostics_fail"):
            raise RuntimeError("drive did not answer")
        return {
            "wheel_drive": {
                "state": "operation_enabled" if self.enabled else "switched_on",
                "speed_m_s": self.v_est,
                "temperature_c": 31.5,
                "faulted": False,
                "firmware": "sim-1.0",
                "link": {"frames_sent": self.control_ticks, "open": True},
            }
        }

    @use_ladder_logic(interval_ms=20, resume_retry_delay=200)
    class Control(LadderLogic["DashboardCart"]):
        def operation(self, iteration: int) -> None:
            cart = self.cart
            if cart.inject_fault:
                cart.inject_fault = False
                raise RuntimeError("injected fault")
            target = cart.v_cmd if cart.enabled else 0.0
            cart.speed += (target - cart.speed) * 0.2
            cart.v_est = cart.speed
            cart.control_ticks += 1

    @use_ladder_logic(interval_ms=200)
    class Telemetry(LadderLogic["DashboardCart"]):
        def operation(self, iteration: int) -> None:
            pass
