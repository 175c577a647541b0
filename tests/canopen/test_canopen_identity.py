"""The identity check before configuring (issue 10, point 2).

CiA 301: 0x1000 "device type" holds the device profile number in its low 16 bits (402 = 0x0192
for a drive, 401 = 0x0191 for generic I/O), 0x1018 the identity (sub 1 vendor-ID, sub 2 product
code). A wrong device is refused before anything is written to it. What went to the node is
seen by a plain python-can bus on the same channel, and classified by the SDO client command
specifier (the top three bits of byte 0, CiA 301).
"""

from __future__ import annotations

import logging
import time

import pytest

from drivers.base import DriverError, DriveState
from drivers.canopen import network as canopen_network
from drivers.canopen.battery import CanOpenBattery
from drivers.canopen.drive import Cia402Drive
from drivers.canopen.settings import CanOpenBatterySettings, Cia402DriveSettings
from drivers.canopen.sim import SimulatedBms, SimulatedCia402Drive
from drivers.config import ConfigError, settings_from_mapping

from .cia301_peer import STOPPED, Cia301Peer
from .conftest import IO_MODULE_EDS, THIRD_PARTY_EDS, TickLoop, received_frames

NODE = 5

SDO_CLIENT_COMMAND = {0: "download segment", 1: "initiate download", 2: "initiate upload",
                      3: "upload segment", 4: "abort", 5: "block upload", 6: "block download"}
WRITES = {"download segment", "initiate download", "block download"}
NMT_STOP, NMT_RESET_COMMUNICATION = 0x02, 0x82


def sdo_requests(frames, node_id):
    """(command, index, subindex) of each SDO request to ``node_id`` (COB-ID 0x600 + id)."""
    return [
        (SDO_CLIENT_COMMAND[frame.data[0] >> 5], frame.data[1] | frame.data[2] << 8, frame.data[3])
        for frame in frames
        if frame.arbitration_id == 0x600 + node_id
    ]


def nmt_commands(frames, node_id):
    return [frame.data[0] for frame in frames if frame.arbitration_id == 0 and frame.data[1] in (0, node_id)]


@pytest.fixture
def io_module(channel):
    peer = Cia301Peer(channel, NODE, IO_MODULE_EDS)
    peer.boot()
    yield peer
    peer.close()


def test_a_node_that_is_not_a_cia402_drive_is_refused_untouched(network, io_module, raw_bus):
    drive = Cia402Drive(network, Cia402DriveSettings(node_id=NODE, name="io"))
    received_frames(raw_bus)
    with pytest.raises(DriverError) as raised:
        drive.open()
    assert str(raised.value) == (
        f"CiA 402 drive 'io' (node 5) on {network.description}: node 5 is not a CiA 402 drive "
        "(device type 0x00030191: device profile 401; a CiA 402 drive has 402 = 0x0192 in the "
        "low 16 bits of 0x1000)"
    )
    assert isinstance(raised.value, canopen_network.WrongDeviceError)
    frames = received_frames(raw_bus)
    assert sdo_requests(frames, NODE) == [("initiate upload", 0x1000, 0)]
    assert nmt_commands(frames, NODE) == []  # not even reset: it answered as it was
    assert io_module.nmt_commands == [] and io_module.state == 0x7F
    drive.read()
    drive.write()
    assert drive.state is DriveState.OFFLINE
    drive.close()


def test_a_stopped_node_is_reset_then_identified_and_refused_with_nothing_written(
    network, io_module, raw_bus
):
    io_module.command(NMT_STOP)  # in STOPPED it serves no SDO (CiA 301): asked after its boot-up
    assert io_module.state == STOPPED
    drive = Cia402Drive(network, Cia402DriveSettings(node_id=NODE, name="io", boot_timeout_s=1.0))
    received_frames(raw_bus)
    with pytest.raises(DriverError, match=r"node 5 is not a CiA 402 drive \(device type 0x00030191"):
        drive.open()
    frames = received_frames(raw_bus)
    requests = sdo_requests(frames, NODE)
    assert not [request for request in requests if request[0] in WRITES], requests
    assert requests[-1] == ("initiate upload", 0x1000, 0)
    assert nmt_commands(frames, NODE) == [NMT_RESET_COMMUNICATION]  # changes no stored value
    drive.close()


def test_vendor_and_product_are_checked_when_configured(simulation, network, raw_bus):
    simulation.add(SimulatedCia402Drive(NODE))  # packaged EDS: vendor-ID 0, product code 0x402
    for settings, message in (
        ({"vendor_id": 0xAC}, r"node 5 has vendor-ID 0x00000000 \(0x1018:01\), the configuration "
                              r"expects vendor_id = 0x000000AC"),
        ({"vendor_id": 0, "product_code": 0x403},
         r"node 5 has product code 0x00000402 \(0x1018:02\), the configuration expects "
         r"product_code = 0x00000403"),
    ):
        drive = Cia402Drive(network, Cia402DriveSettings(node_id=NODE, **settings))
        received_frames(raw_bus)
        with pytest.raises(DriverError, match=message) as raised:
            drive.open()
        assert isinstance(raised.value, canopen_network.WrongDeviceError)
        requests = sdo_requests(received_frames(raw_bus), NODE)
        assert {request[0] for request in requests} == {"initiate upload"}, requests
        drive.close()


def test_the_configured_vendor_and_product_open_and_drive(simulation, network, open_drive):
    simulation.add(SimulatedCia402Drive(NODE, THIRD_PARTY_EDS))  # vendor-ID 0xAC, product 0x402
    drive = open_drive(node_id=NODE, eds_path=THIRD_PARTY_EDS, vendor_id=0xAC, product_code=0x402)
    loop = TickLoop(network, [drive])
    drive.enable()
    drive.set_velocity(600.0)
    loop.run_until(lambda: abs(drive.actual_velocity - 600.0) <= 5.0, 100)


@pytest.mark.timeout(30)
def test_a_device_replaced_by_a_wrong_one_is_refused_at_each_recovery_logged_once(
    simulation, network, open_drive, channel, raw_bus, caplog
):
    caplog.set_level(logging.INFO, logger="ladder")
    sim = simulation.add(SimulatedCia402Drive(NODE))
    drive = open_drive(node_id=NODE, recovery_retry_s=0.1)
    loop = TickLoop(network, [drive])
    drive.enable()
    loop.run_until(lambda: drive.state is DriveState.ENABLED, 15)
    sim.go_silent()  # its power goes; an I/O module answers at its node id instead
    loop.run_until(lambda: drive.state is DriveState.OFFLINE, 30)
    received_frames(raw_bus)
    impostor = Cia301Peer(channel, NODE, IO_MODULE_EDS)
    try:
        impostor.boot()
        loop.run_until(lambda: drive.diagnostics()["recovery_failed"] >= 4, 150)
        assert drive.state is DriveState.OFFLINE
        requests = sdo_requests(received_frames(raw_bus), NODE)
        assert requests and {request[0] for request in requests} == {"initiate upload"}, requests
    finally:
        impostor.close()
    sim.resume(reboot=True)
    loop.run_until(lambda: drive.diagnostics()["recovered"] == 1, 150)
    recovery = [record for record in caplog.records if "recovery failing" in record.getMessage()]
    assert [record.levelname for record in recovery] == ["WARNING", "INFO"], [r.getMessage() for r in recovery]
    assert "node 5 is not a CiA 402 drive (device type 0x00030191" in recovery[0].getMessage()
    failures = drive.diagnostics()["recovery_failed"]
    assert f"({failures} in all: {failures} failed attempt;" in recovery[1].getMessage()


def test_a_bms_is_identified_only_by_what_the_config_names(simulation, network, raw_bus):
    simulation.add(SimulatedBms(9))  # device type 0x000001A2 (CiA 418), product code 0x418
    wrong = CanOpenBattery(network, CanOpenBatterySettings(node_id=9, name="pack", device_type=0x191))
    received_frames(raw_bus)
    with pytest.raises(DriverError, match=(
        r"battery 'pack' \(node 9\) on .*: node 9 has device type 0x000001A2 \(0x1000\), the "
        r"configuration expects device_type = 0x00000191"
    )) as raised:
        wrong.open()
    assert isinstance(raised.value, canopen_network.WrongDeviceError)
    requests = sdo_requests(received_frames(raw_bus), 9)
    assert requests == [("initiate upload", 0x1000, 0)]
    wrong.close()
    right = CanOpenBattery(
        network,
        CanOpenBatterySettings(node_id=9, name="pack", device_type=0x1A2, vendor_id=0, product_code=0x418),
    )
    right.open()
    assert right.online
    right.close()


def test_identity_and_tpdo_watch_settings_are_checked():
    where = "cart.toml [drives.left]"
    with pytest.raises(ConfigError, match=r"\[drives.left\]: tpdo_timeout_syncs: must be 1 .. 32, got 0"):
        settings_from_mapping(Cia402DriveSettings, {"node_id": 3, "tpdo_timeout_syncs": 0}, where)
    with pytest.raises(ConfigError, match=r"vendor_id: must be an UNSIGNED32 \(0..0xFFFFFFFF\), got -1"):
        settings_from_mapping(Cia402DriveSettings, {"node_id": 3, "vendor_id": -1}, where)
    with pytest.raises(ConfigError, match=r"product_code: expected int \| None, got '0x402'"):
        settings_from_mapping(Cia402DriveSettings, {"node_id": 3, "product_code": "0x402"}, where)
    settings = settings_from_mapping(
        Cia402DriveSettings, {"node_id": 3, "vendor_id": 0xAC, "tpdo_timeout_syncs": 5}, where
    )
    assert (settings.vendor_id, settings.product_code, settings.tpdo_timeout_syncs) == (0xAC, None, 5)


def test_a_drive_not_yet_booted_still_gives_the_boot_error_quickly(simulation, network):
    simulation.add(SimulatedCia402Drive(9), power_on=False)
    drive = Cia402Drive(network, Cia402DriveSettings(node_id=9, name="left", boot_timeout_s=0.3))
    started = time.monotonic()
    with pytest.raises(DriverError, match="boot-up"):
        drive.open()
    # One unanswered identity read (sdo_timeout_s) before the reset, then the boot timeout.
    assert time.monotonic() - started < 0.3 + 0.3 + 0.5
