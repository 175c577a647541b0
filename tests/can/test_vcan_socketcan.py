"""The SocketCAN bus on a real vcan (run natively where vcan0 exists, or by tools/vcan-vm)."""

from __future__ import annotations

import subprocess

import can
import pytest

from drivers.canbus import CanBusError, CanBusSettings, open_can_bus

pytestmark = pytest.mark.vcan


def test_socketcan_bus_on_vcan0_sends_and_receives(vcan_channel: str) -> None:
    settings = CanBusSettings(interface="socketcan", channel=vcan_channel)
    with open_can_bus(settings) as sender, open_can_bus(settings) as receiver:
        sender.send(can.Message(arbitration_id=0x321, data=b"\xca\xfe", is_extended_id=False))
        received = receiver.recv(10)
    assert received is not None
    assert (received.arbitration_id, bytes(received.data)) == (0x321, b"\xca\xfe")


def test_missing_channel_vcan9_names_it_and_the_fix(vcan_channel: str) -> None:
    with pytest.raises(CanBusError) as error:
        open_can_bus(CanBusSettings(interface="socketcan", channel="vcan9"))
    assert "no such network interface 'vcan9'" in str(error.value)
    assert "sudo ./vcan_setup.sh vcan9" in str(error.value)


def test_a_vcan_that_is_down_is_refused_with_the_fix(vcan_channel: str) -> None:
    subprocess.run(["ip", "link", "add", "dev", "vcan8", "type", "vcan"], check=True, timeout=30)
    try:
        with pytest.raises(CanBusError, match=r"'vcan8' is down; bring it up with `sudo ./vcan_setup.sh vcan8`"):
            open_can_bus(CanBusSettings(interface="socketcan", channel="vcan8"))
    finally:
        subprocess.run(["ip", "link", "delete", "dev", "vcan8"], timeout=30)
