"""The single-axis loops on the stepped harness: ramp, follow watch, drive loss, low battery.

Real drivers run in real time (background exchanges, heartbeats), so on the fake clock the cart
gets the model drive and battery of :mod:`drivers.models`, which follow the commands at each
``write()`` and keep the drivers' safety rule. They stand in for a bus that cannot exist on fake
time.
"""

from __future__ import annotations

import pytest

from carts.single_axis import SingleAxisCart, TractionSettings
from drivers.base import WantedState
from drivers.models import ModelBattery, ModelDrive
from ladder.testing import SteppedHost


class ModelDriveCart(SingleAxisCart):
    def init(self) -> None:
        self.traction = TractionSettings(wheel_radius_m=0.1, gear_ratio=20.0, max_acceleration_mps2=0.5)
        self.drive = ModelDrive("model")
        self.battery = ModelBattery()


@pytest.fixture
def host():
    host = SteppedHost(ModelDriveCart)
    host.start()
    yield host
    host.stop()


def test_speed_ramps_at_the_acceleration_limit_and_settles_on_the_command(host):
    host.cart.speed_cmd = 1.0
    host.advance(1000)
    assert host.cart.speed == pytest.approx(0.5, abs=0.03)  # 0.5 m/s² for one second
    host.advance(2000)
    assert host.cart.speed == pytest.approx(1.0, abs=0.001)
    assert host.cart.stop_reason == ""


def test_a_wheel_that_stops_following_stops_the_cart_and_toasts_then_waits_for_the_reset(host):
    host.cart.speed_cmd = 1.0
    host.advance(3000)
    host.cart.drive.stuck = True
    host.cart.speed_cmd = 0.2
    host.advance(1500)  # the command ramps down, the wheel stays at 1 m/s: beyond 0.1 m/s for 700 ms
    assert host.cart.stop_reason == "wheel not following its command"
    assert any("does not follow" in toast for toast in host.toasts.recent())
    assert host.cart.drive.velocity_setpoint == 0.0
    host.cart.drive.stuck = False
    host.advance(2000)
    assert any("follows again" in toast for toast in host.toasts.recent())
    # A follow trip is a protective stop: over only with a reset, once the wheel follows again.
    assert host.cart.stop_reason == "waiting for reset_faults after: wheel not following its command"
    assert host.cart.drive.velocity_setpoint == 0.0
    host.cart.reset_faults = True
    host.advance(2000)
    assert any(toast == "reset: driving on" for toast in host.toasts.recent())
    assert host.cart.stop_reason == "" and host.cart.speed == pytest.approx(0.2, abs=0.01)


def test_a_lost_drive_stops_the_cart_until_it_is_back_and_reset(host):
    host.cart.speed_cmd = 0.5
    host.advance(2000)
    host.cart.drive.online = False
    host.advance(100)
    assert host.cart.stop_reason == "drive model offline"
    assert host.cart.drive.velocity_setpoint == 0.0
    assert any("cart stopped" in toast for toast in host.toasts.recent())
    assert host.cart.drive.losses == 1  # the drive forgot its commands once
    host.cart.drive.online = True
    # Back DISABLED; the cart enables it (enabled is true) but holds it at zero until the reset.
    host.advance(2000)
    assert host.cart.drive.wanted_state is WantedState.ENABLED
    assert host.cart.stop_reason == "waiting for reset_faults after: drive model offline"
    assert host.cart.speed == 0.0
    host.cart.enabled = False  # switching enabled off and on is a deliberate restart too
    host.advance(100)
    host.cart.enabled = True
    host.advance(2000)
    assert host.cart.stop_reason == "" and host.cart.speed == pytest.approx(0.5, abs=0.01)


def test_low_battery_limits_speed_with_hysteresis(host):
    host.cart.speed_cmd = 1.0
    host.advance(3000)
    host.cart.battery.state_of_charge = 15.0
    host.advance(1800)
    assert not host.cart.low_battery  # not yet low for the 2 s delay
    host.advance(400)
    assert host.cart.low_battery
    host.advance(3000)
    assert host.cart.speed == pytest.approx(0.375, abs=0.01)  # 25 % of the 1.5 m/s limit
    host.cart.battery.state_of_charge = 25.0  # above the low threshold, below recovery: still low
    host.advance(3000)
    assert host.cart.low_battery
    host.cart.battery.state_of_charge = 31.0
    host.advance(400)
    assert not host.cart.low_battery


def test_shutdown_zeroes_and_closes_the_drive(host):
    host.cart.speed_cmd = 1.0
    host.advance(1000)
    drive = host.cart.drive
    host.stop()
    assert drive.closed and drive.velocity_setpoint == 0.0 and drive.wanted_state is WantedState.DISABLED


def test_battery_silence_is_toasted_after_two_seconds_on_every_outage(host):
    def silent_toasts() -> int:
        return sum(toast.count for toast in host.toasts.recent() if toast == "battery not reporting")

    host.cart.battery.online = False
    host.advance(1800)
    assert silent_toasts() == 0
    host.advance(400)
    assert silent_toasts() == 1
    host.cart.battery.online = True
    host.advance(1000)
    host.cart.battery.online = False  # a second outage is reported again
    host.advance(2200)
    assert silent_toasts() == 2
