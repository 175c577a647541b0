"""The per-tick path builds no CAN message: each RPDO and the SYNC are one message object each,
packed in place, and every frame on the bus still carries that tick's values.

The frames are checked on a plain python-can bus beside the driver, against the RPDO layout of
CiA 402 written out here (controlword UNSIGNED16, target velocity INTEGER32, modes of operation
INTEGER8, in mapping order, little-endian: CiA 301 PDO mapping).
"""

from __future__ import annotations

import os
import struct
import sys
import threading

import can
import pytest

from drivers.canopen.sim import SimulatedCia402Drive

from .conftest import TickLoop, received_frames

NODE = 5
RPDO1 = 0x200 + NODE
SYNC = 0x080
CIA402_VELOCITY_RPDO = struct.Struct("<HiB")  # 0x6040, 0x60FF, 0x6060
ENABLE_OPERATION = 0x000F
PROFILE_VELOCITY_MODE = 3


@pytest.fixture
def sends(network, monkeypatch):
    """Every (message object, COB-ID, data) the driver hands to its bus, in order."""
    sent: list[tuple[int, int, bytes]] = []
    bus = network.network.bus
    original = bus.send

    def recording_send(message: can.Message, timeout: float | None = None) -> None:
        sent.append((id(message), message.arbitration_id, bytes(message.data)))
        original(message, timeout)

    monkeypatch.setattr(bus, "send", recording_send)
    return sent


def test_each_tick_sends_the_same_two_messages_with_the_ticks_values(
    simulation, network, open_drive, raw_bus, sends, monkeypatch
):
    simulation.add(SimulatedCia402Drive(NODE))
    drive = open_drive(node_id=NODE)
    loop = TickLoop(network, [drive])
    drive.enable()
    loop.run_until(lambda: drive.state.value == "enabled", 15)
    received_frames(raw_bus)
    sends.clear()

    made = []
    original_init = can.Message.__init__
    loop_thread = threading.get_ident()

    def counting_init(self, *arguments, **keywords):
        # Made by the driver or python canopen on the loop thread (python-can's virtual bus
        # copies each frame for its receivers: that is the bus's work, not the driver's).
        caller = sys._getframe(1).f_code.co_filename
        if threading.get_ident() == loop_thread and not caller.endswith(os.path.join("can", "message.py")):
            made.append((keywords.get("arbitration_id"), caller))
        original_init(self, *arguments, **keywords)

    monkeypatch.setattr(can.Message, "__init__", counting_init)
    commands = [100.0 * tick for tick in range(1, 21)]
    for rpm in commands:
        loop.tick(lambda rpm=rpm: drive.set_velocity(rpm))
    monkeypatch.setattr(can.Message, "__init__", original_init)

    assert made == [], "a tick built can.Message objects"
    rpdos = [(identity, data) for identity, cob_id, data in sends if cob_id == RPDO1]
    syncs = [(identity, data) for identity, cob_id, data in sends if cob_id == SYNC]
    assert len(rpdos) == len(syncs) == len(commands)
    assert len({identity for identity, _ in rpdos}) == 1 and len({identity for identity, _ in syncs}) == 1
    assert {data for _, data in syncs} == {b""}

    # What the bus carried (copied by the virtual bus as each frame went out): this tick's values.
    on_the_bus = [message for message in received_frames(raw_bus) if message.arbitration_id == RPDO1]
    assert [CIA402_VELOCITY_RPDO.unpack(bytes(message.data)) for message in on_the_bus] == [
        (ENABLE_OPERATION, int(rpm), PROFILE_VELOCITY_MODE) for rpm in commands
    ]
    assert drive.diagnostics()["rpdo_sent"] >= len(commands)


def test_a_value_the_layout_cannot_hold_raises_and_sends_nothing(network, sends):
    frame = network.pdo_frame(0x201, struct.Struct("<H"))
    assert network.send_pdo(frame, 0x1234) is True
    with pytest.raises(struct.error):
        network.send_pdo(frame, 0x1_0000)  # a caller's bug, not a bus fault
    assert [(cob_id, data) for _, cob_id, data in sends] == [(0x201, b"\x34\x12")]
    assert network.diagnostics()["send_errors"] == 0
