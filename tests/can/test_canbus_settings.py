"""CanBusSettings read from mappings, and buses that need no kernel CAN (virtual)."""

from __future__ import annotations

import can
import pytest

from drivers.canbus import CanBusError, CanBusSettings, open_can_bus
from drivers.config import ConfigError


def test_settings_read_with_python_can_names_and_extra_options() -> None:
    settings = CanBusSettings.from_mapping(
        {
            "interface": "udp_multicast",
            "channel": "239.74.163.2",
            "fd": False,
            "options": {"port": 43113, "hop_limit": 1},
        },
        "cart.toml [can]",
    )
    assert settings.bus_arguments() == {
        "interface": "udp_multicast",
        "channel": "239.74.163.2",
        "receive_own_messages": False,
        "fd": False,
        "port": 43113,
        "hop_limit": 1,
    }
    assert CanBusSettings.from_mapping(settings.to_mapping(), "round trip") == settings


def test_defaults_are_socketcan_vcan0_with_the_interfaces_own_bitrate() -> None:
    settings = CanBusSettings.from_mapping({}, "cart.toml [can]")
    assert (settings.interface, settings.channel, settings.bitrate) == ("socketcan", "vcan0", None)
    assert "bitrate" not in settings.bus_arguments()


@pytest.mark.parametrize(
    ("mapping", "key", "words"),
    [
        ({"interface": "sockcan"}, "interface", "unknown CAN interface 'sockcan'"),
        ({"bitrate": 0}, "bitrate", "positive"),
        ({"bitrate": "500k"}, "bitrate", "expected"),
        ({"channel": ""}, "channel", "must not be empty"),
        ({"options": {"channel": "can1"}}, "options", "'channel' is a setting of its own"),
        ({"chanel": "vcan0"}, "chanel", "unknown setting"),
    ],
)
def test_bad_settings_name_the_source_the_key_and_the_value(
    mapping: dict, key: str, words: str
) -> None:
    with pytest.raises(ConfigError) as error:
        CanBusSettings.from_mapping(mapping, "cart.toml [can]")
    assert error.value.key == key
    assert str(error.value).startswith(f"cart.toml [can]: {key}: ")
    assert words in str(error.value)


def test_options_are_copied_so_later_changes_to_the_mapping_change_nothing() -> None:
    options = {"port": 1}
    settings = CanBusSettings(interface="udp_multicast", channel="239.74.163.2", options=options)
    options["port"] = 2
    assert settings.options == {"port": 1}


def test_virtual_buses_on_one_channel_exchange_frames() -> None:
    settings = CanBusSettings(interface="virtual", channel="canbus-settings-test")
    with open_can_bus(settings) as sender, open_can_bus(settings) as receiver:
        sender.send(can.Message(arbitration_id=0x42, data=b"\x07", is_extended_id=False))
        received = receiver.recv(5)
    assert received is not None and bytes(received.data) == b"\x07"


def test_receive_own_messages_is_passed_to_the_interface() -> None:
    settings = CanBusSettings(
        interface="virtual", channel="canbus-own-messages", receive_own_messages=True
    )
    with open_can_bus(settings) as bus:
        bus.send(can.Message(arbitration_id=0x43, is_extended_id=False))
        assert bus.recv(5) is not None


def test_unknown_interface_made_in_code_is_a_bus_error_naming_it() -> None:
    with pytest.raises(CanBusError, match="interface: unknown CAN interface 'sockcan'"):
        open_can_bus(CanBusSettings(interface="sockcan"))


def test_udp_multicast_refuses_receive_own_messages_with_the_reason() -> None:
    settings = CanBusSettings(
        interface="udp_multicast", channel="239.74.163.2", receive_own_messages=True
    )
    with pytest.raises(CanBusError, match="always gets its own frames back"):
        open_can_bus(settings)
