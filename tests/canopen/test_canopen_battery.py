"""The CANopen battery driver against the simulated BMS."""

from __future__ import annotations

import time

import pytest

from drivers.base import DriverError
from drivers.canopen.battery import CanOpenBattery
from drivers.canopen.settings import CanOpenBatterySettings
from drivers.canopen.sim import SimulatedBms
from drivers.config import ConfigError, settings_from_mapping


def test_battery_reads_measurements_without_blocking_and_they_discharge(simulation, network):
    bms = simulation.add(
        SimulatedBms(9, state_of_charge=80.0, load_current_a=12.0, time_scale=600.0)
    )
    battery = CanOpenBattery(network, CanOpenBatterySettings(node_id=9, period_ms=100))
    battery.open()
    assert battery.online
    first = battery.state_of_charge
    assert 70.0 < first <= 80.0
    assert battery.current == pytest.approx(12.0, abs=0.01)
    assert 14 * 3.0 < battery.voltage < 14 * 4.15
    assert 20.0 < battery.temperature < 60.0
    # read() must not wait on the bus: time it
    started = time.perf_counter()
    for _ in range(100):
        battery.read()
    assert (time.perf_counter() - started) / 100 < 0.001
    deadline = time.monotonic() + 3.0
    while battery.state_of_charge >= first - 0.5 and time.monotonic() < deadline:
        time.sleep(0.05)  # the 5 Hz loop's own period
        battery.read()
    assert battery.state_of_charge < first - 0.5  # 600x time: ~2 %/s at 12 A on 20 Ah
    assert battery.diagnostics()["tpdo_received"] >= 3
    bms.go_silent()
    deadline = time.monotonic() + 2.0
    while battery.online and time.monotonic() < deadline:
        time.sleep(0.05)
        battery.read()
    assert not battery.online
    battery.close()


def test_a_missing_bms_gives_a_clear_error(simulation, network):
    battery = CanOpenBattery(
        network, CanOpenBatterySettings(node_id=12, name="pack", boot_timeout_s=0.2)
    )
    with pytest.raises(DriverError, match=r"battery 'pack' \(node 12\).*no boot-up"):
        battery.open()
    battery.read()
    assert not battery.online


def test_battery_settings_are_checked():
    with pytest.raises(ConfigError, match="period_ms"):
        settings_from_mapping(CanOpenBatterySettings, {"node_id": 9, "period_ms": 0}, "cart.toml")
