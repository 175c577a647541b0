"""The Modbus BMS driver: values from the simulated BMS, and a server that goes away and returns."""

from __future__ import annotations

import math
import time

import pytest

from drivers.base import DriveNotFoundError
from drivers.modbus.battery import ModbusBattery, ModbusBatterySettings
from drivers.modbus.sim import SimulatedBattery, SimulatedModbusServer


def read_until(battery: ModbusBattery, condition, seconds: float) -> bool:
    """Read at 5 Hz (the battery loop's rate, to deadlines) until ``condition()`` holds."""
    start = time.monotonic()
    tick = 0
    while time.monotonic() - start < seconds:
        battery.read()
        if condition():
            return True
        tick += 1
        time.sleep(max(0.0, start + tick * 0.2 - time.monotonic()))
    return False


@pytest.mark.timeout(60)
def test_bms_values_offline_when_server_gone_and_back_when_it_returns() -> None:
    sim = SimulatedBattery(state_of_charge=75.0, load_a=12.0)
    server = SimulatedModbusServer([sim], tcp=("127.0.0.1", 0)).start()
    port = server.port
    battery = ModbusBattery(
        ModbusBatterySettings.from_mapping(
            {"name": "bms", "link": {"port": port, "device_id": 2, "reconnect_max_s": 0.2}}
        )
    )
    battery.open()
    try:
        assert battery.online
        assert battery.state_of_charge == pytest.approx(75.0, abs=0.2)
        assert battery.current == pytest.approx(12.0, abs=0.01)
        assert 40.0 < battery.voltage < 55.0 and battery.temperature == pytest.approx(25.0, abs=1.0)

        server.stop()
        assert read_until(battery, lambda: not battery.online, 5.0)
        health = battery.diagnostics()
        assert health["online"] is False and health["link_errors"] >= 1
        assert "bms" in health["last_error"]

        server = SimulatedModbusServer([sim], tcp=("127.0.0.1", port)).start()
        assert read_until(battery, lambda: battery.online, 5.0)
        assert not math.isnan(battery.state_of_charge) and battery.diagnostics()["reconnects"] >= 1
    finally:
        battery.close()
        server.stop()


def test_bms_open_with_no_server_names_it(tcp_port: int) -> None:
    battery = ModbusBattery(ModbusBatterySettings.from_mapping({"name": "pack", "link": {"port": tcp_port}}))
    with pytest.raises(DriveNotFoundError, match=rf"pack.*127\.0\.0\.1:{tcp_port}"):
        battery.open()
    battery.close()
