"""CANopen trouble is logged once when it starts and once when it ends (issue 10, point 13).

EMCY frames are sent raw from a plain python-can bus, laid out as CiA 301 says: COB-ID
0x080 + node id, bytes 0-1 the error code (little endian), byte 2 the error register, bytes 3-7
manufacturer data. Code 0x0000 with a clear register is "error reset or no error".
"""

from __future__ import annotations

import logging
import struct

import can
import pytest

from drivers.base import DriveState
from drivers.canopen.sim import SimulatedCia402Drive

from .conftest import TickLoop

NODE = 5
EXCESS_TEMPERATURE_DEVICE = 0x4210  # CiA 301 error code table: temperature, device
TEMPERATURE_AND_GENERIC = 0x09  # error register: bit 0 generic error, bit 3 temperature
ERROR_RESET = 0x0000
# A flood of EMCY frames keeps the simulated drive's heartbeat thread from the GIL: beside the
# whole suite and a CPU hog it was silent for 716 ms, which the tests' usual 300 ms would call
# a lost drive. These tests judge the log of the flood, not loss detection.
FLOODED_HEARTBEAT_TIMEOUT_MS = 5000


def emcy(code: int, register: int) -> can.Message:
    data = struct.pack("<HB5s", code, register, b"\x01\x02\x03\x04\x05")
    return can.Message(arbitration_id=0x080 + NODE, data=data, is_extended_id=False)


def canopen_records(caplog):
    return [record for record in caplog.records if record.name.startswith("ladder.drivers.canopen")]


@pytest.mark.timeout(30)
def test_two_thousand_emcy_frames_give_two_log_records(simulation, network, open_drive, raw_bus, caplog):
    simulation.add(SimulatedCia402Drive(NODE))
    drive = open_drive(node_id=NODE, heartbeat_timeout_ms=FLOODED_HEARTBEAT_TIMEOUT_MS)
    loop = TickLoop(network, [drive])
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 15)
    caplog.set_level(logging.INFO, logger="ladder")
    caplog.clear()
    frames = emcy(EXCESS_TEMPERATURE_DEVICE, TEMPERATURE_AND_GENERIC)
    for _ in range(20):  # 100 a tick: a drive repeating its EMCY as fast as the bus takes them
        loop.tick(lambda: [raw_bus.send(frames) for _ in range(100)])
    raw_bus.send(emcy(ERROR_RESET, 0x00))
    loop.run_until(lambda: drive.diagnostics()["emcy_received"] == 2001, 50)
    records = canopen_records(caplog)
    assert [record.levelname for record in records] == ["WARNING", "INFO"], [r.getMessage() for r in records]
    start, end = (record.getMessage() for record in records)
    assert start.startswith("CiA 402 drive 'node 5' (node 5): EMCY: EMCY 0x4210 ")
    assert start.endswith("(error register 0x09)")
    assert "cleared by EMCY 0x0000 (error reset)" in end
    assert "(2000 in all: 2000 0x4210;" in end
    assert drive.state is DriveState.ENABLED  # a warning EMCY, not a fault


@pytest.mark.timeout(30)
def test_a_fault_episode_ends_when_the_drive_leaves_fault(simulation, network, open_drive, raw_bus, caplog):
    sim = simulation.add(SimulatedCia402Drive(NODE))
    drive = open_drive(node_id=NODE, heartbeat_timeout_ms=FLOODED_HEARTBEAT_TIMEOUT_MS)
    loop = TickLoop(network, [drive])
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 15)
    caplog.set_level(logging.INFO, logger="ladder")
    caplog.clear()
    sim.inject_fault(0x2310, register=0x03)  # FAULT and one EMCY; then it repeats it
    for _ in range(5):
        loop.tick(lambda: [raw_bus.send(emcy(0x2310, 0x03)) for _ in range(100)])
    loop.run_until(lambda: drive.state is DriveState.FAULT and drive.diagnostics()["emcy_received"] == 501, 50)
    assert drive.fault is not None and drive.fault.code == 0x2310
    drive.reset_fault()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 15)
    records = canopen_records(caplog)
    assert [record.levelname for record in records] == ["WARNING", "INFO"], [r.getMessage() for r in records]
    assert "EMCY 0x2310" in records[0].getMessage()
    assert "(501 in all: 501 0x2310;" in records[1].getMessage()


def test_a_run_of_failed_sends_is_one_warning_and_one_end(simulation, network, open_drive, channel, caplog):
    simulation.add(SimulatedCia402Drive(NODE))
    open_drive(node_id=NODE)
    caplog.set_level(logging.INFO, logger="ladder")
    caplog.clear()
    working = network.network.bus
    broken = can.Bus(interface="virtual", channel=channel)
    broken.shutdown()  # python-can refuses every send on it
    network.network.bus = broken
    try:
        for _ in range(300):
            assert network.send_sync() is False
    finally:
        network.network.bus = working
    assert network.send_sync() is True
    records = canopen_records(caplog)
    assert [record.levelname for record in records] == ["WARNING", "INFO"], [r.getMessage() for r in records]
    assert records[0].getMessage().startswith(f"CAN bus {network.description}: sends failing: send of 0x080 failed:")
    assert "ended: 0x080 sent" in records[1].getMessage()
    assert "(300 in all: 300 failed send;" in records[1].getMessage()
    assert network.diagnostics()["send_errors"] == 300
