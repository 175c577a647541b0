"""The lift's loops on a fake clock: model devices, no bus, minutes of logic in milliseconds.

Run: python -m pytest docs/examples/lift/test_lift.py
"""

from pathlib import Path

import pytest

from drivers.base import WantedState
from drivers.config import ConfigError
from drivers.models import ModelBattery, ModelDrive
from ladder.plugins import load_cart_class
from ladder.testing import SteppedHost

# The cart file loaded the way `ladder bench` loads it, so this runs from any folder.
LiftCart = load_cart_class(f"{Path(__file__).with_name('lift.py')}:LiftCart")

# The real lift's hoist: 4096 counts a motor turn, 30:1, a drum of 0.3 m a turn (409600 a metre).
UNITS = {"counts_per_revolution": 4096, "gear_ratio": 30.0, "lead_m_per_revolution": 0.3}
CONFIG = {
    "hoist": {"node_id": 1, "mode_of_operation": "position", "units": UNITS},
    "lift": {"floor_heights_m": [0.0, 3.0, 6.0]},
}


class LiftOnModels(LiftCart):
    """The lift with model devices where init() would open the real ones."""

    def open_devices(self) -> None:
        # The model converts with the hoist's [units] as the real driver does. 1228800 position
        # units a second is 3 m/s; one write() is one 20 ms tick.
        self.hoist = ModelDrive("hoist", mode="position", units=self.settings.hoist.units,
                                position_speed_counts_s=1_228_800.0)
        self.battery = ModelBattery(state_of_charge=80.0)


@pytest.fixture
def host():
    host = SteppedHost(LiftOnModels, CONFIG)
    host.start()
    yield host
    host.stop()


def toasts(host: SteppedHost) -> list[str]:
    return [str(toast) for toast in host.toasts.recent()]


def test_the_lift_goes_to_a_floor_and_says_so(host):
    host.advance(200)
    assert host.cart.floor == 0
    host.cart.floor_cmd = 2
    host.advance(1000)  # 6 m at 3 m/s: under way
    assert host.cart.floor == -1 and 0.0 < host.cart.height_m < 6.0
    host.advance(2000)
    assert host.cart.floor == 2 and host.cart.height_m == pytest.approx(6.0)
    assert host.cart.hoist.position_setpoint == 6 * 409600  # the drive got counts
    assert toasts(host)[-2:] == ["at floor 0", "at floor 2"]


def test_a_floor_that_does_not_exist_holds_the_car(host):
    host.cart.floor_cmd = 5
    host.advance(1000)
    assert host.cart.stop_reason == "no floor 5 (floors 0..2)"
    assert host.cart.height_m == 0.0


def test_a_lost_hoist_stops_the_lift_until_a_reset_and_the_target_is_sent_again(host):
    host.cart.floor_cmd = 2
    host.advance(1000)
    host.cart.hoist.online = False  # lost: the drive forgets its target and comes back DISABLED
    host.advance(100)
    assert host.cart.stop_reason == "hoist offline" and host.cart.floor == -1
    height = host.cart.height_m
    host.advance(1000)
    assert host.cart.height_m == height
    host.cart.hoist.online = True
    host.advance(3000)  # back, but a protective stop ends only with the operator's reset
    assert host.cart.stop_reason == "waiting for reset_faults after: hoist offline"
    assert host.cart.height_m == height
    host.cart.reset_faults = True
    host.advance(3000)
    assert host.cart.stop_reason == "" and host.cart.floor == 2
    assert "hoist offline: lift stopped" in toasts(host)


def test_a_low_battery_sends_the_lift_down_until_it_recovers(host):
    host.cart.floor_cmd = 2
    host.advance(3000)
    host.cart.battery.state_of_charge = 15.0
    host.advance(2400)  # below 20 % for the 2 s delay
    assert host.cart.low_battery
    assert "battery low (15 %): the lift goes down to floor 0" in toasts(host)
    host.advance(3000)
    assert host.cart.floor == 0
    host.cart.battery.state_of_charge = 35.0
    host.advance(3000)
    assert not host.cart.low_battery and host.cart.floor == 2


@pytest.mark.parametrize(("hoist", "key", "words"), [
    ({"mode_of_operation": "cyclic_position", "cycle_period_ms": 20}, "mode_of_operation",
     "must be 'position' (1, profile position) for a lift, got 'cyclic_position'"),
    ({"units": {"gear_ratio": 30.0, "lead_m_per_revolution": 0.3}}, "counts_per_revolution", "is needed"),
    ({"units": {"counts_per_revolution": 4096}}, "lead_m_per_revolution", "is needed"),
])
def test_a_hoist_config_the_lift_cannot_run_is_refused_naming_the_key(hoist, key, words):
    config = {**CONFIG, "hoist": {**CONFIG["hoist"], **hoist}}
    with pytest.raises(ConfigError, match=key) as error:
        LiftCart.check_config(config, "lift.toml")
    assert str(error.value).startswith("lift.toml: hoist") and words in str(error.value)


def test_shutdown_leaves_the_hoist_disabled_and_closed(host):
    host.cart.floor_cmd = 1
    host.advance(500)
    hoist = host.cart.hoist
    host.stop()
    assert hoist.closed and hoist.wanted_state is WantedState.DISABLED
