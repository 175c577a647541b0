"""SocketCAN open errors on this host: a kernel without CAN, a missing channel, a down link.

The kernel check is replaced only where the real condition cannot exist here (a kernel with
CAN, to reach the channel checks); the errors themselves come from the real kernel and the real
python-can.
"""

from __future__ import annotations

import errno

import pytest

import drivers.canbus as canbus
from drivers.canbus import CanBusError, CanBusSettings, network_interface_is_up, open_can_bus

no_kernel_can = pytest.mark.skipif(
    canbus.kernel_has_socketcan(), reason="this kernel has CAN; the no-CAN path needs one without"
)


@no_kernel_can
def test_socketcan_on_a_kernel_without_can_says_so_and_names_every_fix() -> None:
    with pytest.raises(CanBusError) as error:
        open_can_bus(CanBusSettings(interface="socketcan", channel="vcan0"))
    message = str(error.value)
    assert "channel 'vcan0'" in message
    assert "this kernel has no SocketCAN support" in message and "errno 97" in message
    assert "sudo ./vcan_setup.sh vcan0" in message
    assert 'interface = "virtual"' in message
    assert "tools/vcan-vm" in message


@no_kernel_can
def test_python_cans_own_errno_97_is_explained_too(monkeypatch: pytest.MonkeyPatch) -> None:
    # Skip the early checks so that python-can itself meets the kernel without CAN.
    monkeypatch.setattr(canbus, "kernel_has_socketcan", lambda: True)
    monkeypatch.setattr(canbus, "network_interface_is_up", lambda name: True)
    with pytest.raises(CanBusError) as error:
        open_can_bus(CanBusSettings(interface="socketcan", channel="vcan0"))
    assert isinstance(error.value.__cause__, OSError)
    assert error.value.__cause__.errno == errno.EAFNOSUPPORT
    assert "no SocketCAN support (errno 97)" in str(error.value)
    assert "sudo ./vcan_setup.sh vcan0" in str(error.value)


def test_missing_vcan_channel_names_it_and_vcan_setup(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(canbus, "kernel_has_socketcan", lambda: True)
    with pytest.raises(CanBusError) as error:
        open_can_bus(CanBusSettings(interface="socketcan", channel="vcan9"))
    assert "no such network interface 'vcan9'" in str(error.value)
    assert "sudo ./vcan_setup.sh vcan9" in str(error.value)


def test_missing_hardware_channel_points_at_the_adapter(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(canbus, "kernel_has_socketcan", lambda: True)
    with pytest.raises(CanBusError, match=r"no such network interface 'can7'.*CAN adapter"):
        open_can_bus(CanBusSettings(interface="socketcan", channel="can7"))


def test_a_down_interface_is_refused_before_the_first_send(
    network_namespace, monkeypatch: pytest.MonkeyPatch
) -> None:
    # In a namespace of its own, loopback can be taken down without harm: a real down link.
    assert network_namespace.run(["ip", "link", "set", "lo", "down"]).returncode == 0
    monkeypatch.setattr(canbus, "kernel_has_socketcan", lambda: True)
    with pytest.raises(CanBusError, match=r"network interface 'lo' is down; bring it up"):
        network_namespace.call_inside(
            open_can_bus, CanBusSettings(interface="socketcan", channel="lo")
        )


def test_interface_state_is_read_from_the_kernel() -> None:
    assert network_interface_is_up("lo") is True
    assert network_interface_is_up("nosuchlink0") is None
