"""Faults reach simulators in the child process, over its JSON-lines control channel, and its
device samples come back on the cart's time axis (time.monotonic() is system-wide)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from bench import read_bench_settings, start_bench
from drivers.base import DriverError
from ladder.configfile import read_toml

CONFIG = Path(__file__).resolve().parents[2] / "carts" / "configs" / "modbus_vfd.bench.toml"


@pytest.fixture
def peers():
    raw = read_toml(str(CONFIG))
    config = {key: value for key, value in raw.items() if key != "bench"}
    peers, settings = start_bench(raw["bench"], config, str(CONFIG))
    assert read_bench_settings(raw["bench"], "x").simulators_in == "auto"
    yield peers
    peers.stop()


def wait_for_sample(peers, condition, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for when, devices in peers.take_samples():
            if condition(devices):
                return when, devices
        time.sleep(0.01)  # polling a queue another thread fills
    raise AssertionError("no such sample within the time")


@pytest.mark.timeout(60)
def test_a_fault_reaches_the_simulator_in_the_child_process(peers):
    assert peers.where["vfd"].startswith("child process")
    peers.start_sampling(0.02)
    before = time.monotonic()
    applied = peers.inject("vfd", "drive", "fault", code=33)
    assert before <= applied <= time.monotonic()
    when, devices = wait_for_sample(peers, lambda devices: devices["vfd:drive"]["fault_code"] == 33)
    assert applied <= when <= time.monotonic()
    assert devices["vfd:drive"]["enabled"] is False
    peers.inject("vfd", "bms", "state_of_charge", percent=12.5)
    _, devices = wait_for_sample(peers, lambda devices: devices["vfd:bms"]["state_of_charge"] < 13)
    assert devices["vfd:bms"]["state_of_charge"] == pytest.approx(12.5, abs=0.01)
    peers.inject("vfd", None, "server_down")
    wait_for_sample(peers, lambda devices: devices["vfd:server"]["up"] is False)


@pytest.mark.timeout(60)
def test_a_fault_the_child_cannot_carry_out_is_an_error_naming_why(peers):
    with pytest.raises(DriverError, match="no register 'speed' \\(registers: control, setpoint, actual"):
        peers.inject("vfd", "drive", "exception", register="speed", code=4)
    with pytest.raises(ValueError, match="vfd:drive \\(a modbus drive\\) has no fault 'heartbeat_stop'"):
        peers.inject("vfd", "drive", "heartbeat_stop")
    peers.inject("vfd", "drive", "stall")  # the channel still works after an error
    assert peers.observe()["vfd:drive"]["stall"] is True
