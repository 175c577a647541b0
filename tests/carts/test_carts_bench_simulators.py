"""Bench simulators from ``[bench]`` tables: a Modbus BMS alone, and which units a Modbus entry holds."""

from __future__ import annotations

import pytest
from pymodbus.client import ModbusTcpClient

from bench import BenchPeers, read_bench_settings
from drivers.config import ConfigError
from drivers.modbus import ModbusBattery, ModbusBatterySettings, ModbusLinkSettings
from tests.support import time_factor


@pytest.mark.parametrize("simulators_in", ["cart", "process"])
def test_a_modbus_simulator_holds_a_bms_alone_at_unit_1(simulators_in):
    table = {
        "simulators_in": simulators_in,
        "simulator": [{"kind": "modbus", "name": "bms", "bms_id": 1, "bms_state_of_charge": 64.0}],
    }
    settings = read_bench_settings(table, "lift.bench.toml")
    with BenchPeers(settings, {}, "lift.bench.toml") as peers:
        port = peers.values["bms"]["port"]
        battery = ModbusBattery(ModbusBatterySettings(link=ModbusLinkSettings(port=port, device_id=1)))
        battery.open()
        try:
            assert battery.online
            assert battery.state_of_charge == pytest.approx(64.0, abs=0.2)
        finally:
            battery.close()
        client = ModbusTcpClient("127.0.0.1", port=port, timeout=2.0 * time_factor())
        assert client.connect()
        try:
            # Unit 1 is the BMS: the drive's control word (holding register 0) is not there.
            reply = client.read_holding_registers(0, count=1, device_id=1)
            assert reply.isError() and reply.exception_code == 2
        finally:
            client.close()


def units(simulator: dict) -> tuple[int | None, int | None]:
    settings = read_bench_settings({"simulator": [{"kind": "modbus", **simulator}]}, "bench.toml")
    entry = settings.simulators[0]
    return entry.simulated_drive_id, entry.bms_id


def test_which_units_a_modbus_entry_simulates():
    assert units({}) == (1, None)  # a bare entry is a drive, as it always was
    assert units({"bms_id": 2}) == (None, 2)  # a BMS alone
    assert units({"bms_id": 2, "drive_table": "traction"}) == (1, 2)  # a drive's map: a drive too
    assert units({"drive_id": 3, "bms_id": 2}) == (3, 2)


@pytest.mark.parametrize(("simulator", "message"), [
    ({"drive_id": 2, "bms_id": 2},
     "bench.toml: bench.simulator[0]: drive_id: the drive and the BMS would share unit 2"),
    ({"bms_id": 1, "drive_table": "traction"},
     "drive_id: the drive (unit 1 by default, as drive_table is given) and the BMS would share unit 1"),
    ({"bms_id": 0}, "bms_id: a simulated station's unit id is 1..247, got 0"),
    ({"drive_id": 248}, "drive_id: a simulated station's unit id is 1..247, got 248"),
])
def test_units_that_cannot_be_simulated_are_refused_by_name(simulator, message):
    with pytest.raises(ConfigError) as raised:
        units(simulator)
    assert message in str(raised.value)
