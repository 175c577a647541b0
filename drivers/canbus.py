"""Opening a python-can bus from settings: the one place every CAN driver gets its bus from.

The setting names are python-can's own (the keyword arguments of ``can.Bus`` and the keys of its
``~/.canrc`` sections): ``interface``, ``channel``, ``bitrate``, ``receive_own_messages``, ``fd``,
``data_bitrate``; any further interface-specific keyword argument goes in ``options``. python-can's
config files and ``CAN_*`` environment variables are deliberately not consulted: the settings
are the whole truth, so a bench and a cart open the same bus from the same file.

A bus that cannot be opened raises :class:`CanBusError` saying what is missing (SocketCAN in the
kernel, the channel, the link being up, the interface's driver) and how to fix it.

:func:`observe_opened_buses` lets a CAN log (``drivers.canlog``) learn of every bus opened here.

A ``virtual`` bus exists inside one process; :mod:`drivers.canhub` carries one to this user's
other processes on the machine, with neither root nor kernel CAN (the interface ``ladder_hub``).
"""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import logging
import socket
import struct
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import can

from drivers.base import DriverError
from drivers.config import setting, settings_from_mapping

logger = logging.getLogger("ladder.drivers.canbus")

#: How to get a SocketCAN channel or a bus without one, quoted in error messages.
FIX_VCAN = "create it with `sudo ./vcan_setup.sh {channel}`"
FIX_NO_KERNEL_CAN = (
    "use a kernel with CAN support and run `sudo ./vcan_setup.sh {channel}`, "
    'or set interface = "virtual" for a bench in one process, '
    "or run the SocketCAN tests in a VM with `tools/vcan-vm`"
)

#: Called with (settings, bus) after each bus :func:`open_can_bus` opened.
BusObserver = Callable[["CanBusSettings", can.BusABC], None]
_observers: list[BusObserver] = []
_observers_lock = threading.Lock()

_IFF_UP = 0x1
_SIOCGIFFLAGS = 0x8913
_SETTING_NAMES = ("interface", "channel", "bitrate", "receive_own_messages", "fd", "data_bitrate")


class CanBusError(DriverError):
    """A CAN bus could not be opened; the message names the channel and the fix."""

    def __init__(self, settings: CanBusSettings, message: str) -> None:
        self.settings = settings
        super().__init__(f"CAN bus {settings.interface} channel {settings.channel!r}: {message}")


@dataclass(frozen=True)
class CanBusSettings:
    """Which CAN bus to open, in python-can's terms.

    ``bitrate`` and ``fd`` left as None keep the interface's own default (SocketCAN takes its
    bitrate from the kernel link, set with ``ip link``). ``options`` holds further keyword
    arguments for the interface, e.g. ``{"port": 43113}`` for ``udp_multicast``.
    """

    interface: str = setting("socketcan", doc="a python-can interface name (`socketcan`, `virtual`, `udp_multicast`, ...)")
    channel: str = setting("vcan0", doc="the interface's channel; not empty")
    bitrate: int | None = setting(None, unit="bit/s", doc="positive; absent: the interface's own (SocketCAN takes it from the link, set with `ip link`)")
    receive_own_messages: bool = setting(False, doc="passed to python-can")
    fd: bool | None = setting(None, doc="CAN FD; absent: the interface's default")
    data_bitrate: int | None = setting(None, unit="bit/s", doc="the CAN FD data phase bitrate; positive; absent: the interface's default")
    options: Mapping[str, Any] = setting(factory=dict, doc='further keyword arguments for the interface, e.g. `{ port = 43113 }` for `udp_multicast`')

    def __post_init__(self) -> None:
        # An own copy, so that changing the caller's mapping later changes nothing here.
        object.__setattr__(self, "options", dict(self.options))

    def validate(self) -> None:
        """Raise ValueError (with ``key`` set) for a value python-can would refuse or misread."""
        if self.interface not in can.interfaces.VALID_INTERFACES:
            raise _setting_error(
                "interface",
                f"unknown CAN interface {self.interface!r} "
                f"(python-can knows: {', '.join(sorted(can.interfaces.VALID_INTERFACES))})",
            )
        if not self.channel:
            raise _setting_error("channel", "must not be empty")
        for name in ("bitrate", "data_bitrate"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise _setting_error(name, f"must be a positive number of bit/s, got {value!r}")
        clashing = sorted(set(self.options) & set(_SETTING_NAMES))
        if clashing:
            raise _setting_error(
                "options", f"{clashing[0]!r} is a setting of its own; set it outside options"
            )

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any] | None, where: str) -> CanBusSettings:
        """Read settings from a mapping (a TOML table); ``where`` names it in errors."""
        return settings_from_mapping(cls, mapping, where)

    def to_mapping(self) -> dict[str, Any]:
        """The settings as a plain mapping that :meth:`from_mapping` reads back (e.g. as JSON)."""
        values = dataclasses.asdict(self)
        values["options"] = dict(self.options)
        return values

    def bus_arguments(self) -> dict[str, Any]:
        """The keyword arguments for ``can.Bus`` these settings stand for."""
        arguments: dict[str, Any] = {
            "interface": self.interface,
            "channel": self.channel,
            "receive_own_messages": self.receive_own_messages,
        }
        for name in ("bitrate", "fd", "data_bitrate"):
            value = getattr(self, name)
            if value is not None:
                arguments[name] = value
        arguments.update(self.options)
        return arguments


def _setting_error(key: str, message: str) -> ValueError:
    error = ValueError(message)
    error.key = key  # type: ignore[attr-defined]  # read by settings_from_mapping
    return error


def kernel_has_socketcan() -> bool:
    """True when this kernel can create CAN sockets (False where CAN is not built in)."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return False
    try:
        probe = socket.socket(family, socket.SOCK_RAW, getattr(socket, "CAN_RAW", 1))
    except OSError as error:
        if error.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return False
        raise
    probe.close()
    return True


def network_interface_is_up(name: str) -> bool | None:
    """Whether network interface ``name`` is administratively up; None if it does not exist.

    Asks the kernel in the caller's network namespace (``/sys/class/net`` may show another).
    """
    try:
        socket.if_nametoindex(name)
    except OSError:
        return None
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        request = struct.pack("16sH14x", name.encode()[:15], 0)
        try:
            reply = fcntl.ioctl(probe.fileno(), _SIOCGIFFLAGS, request)
        except OSError as error:
            if error.errno in (errno.ENODEV, errno.ENXIO):
                return None
            raise
    (flags,) = struct.unpack_from("H", reply, 16)
    return bool(flags & _IFF_UP)


def _check_socketcan_channel(settings: CanBusSettings) -> None:
    channel = settings.channel
    if not kernel_has_socketcan():
        raise CanBusError(
            settings,
            "this kernel has no SocketCAN support (creating a CAN socket fails with errno 97, "
            f"EAFNOSUPPORT); {FIX_NO_KERNEL_CAN.format(channel=channel)}",
        )
    up = network_interface_is_up(channel)
    if up is None:
        fix = (
            FIX_VCAN.format(channel=channel)
            if channel.startswith("vcan")
            else "check that the CAN adapter is connected (`ip link` lists it)"
        )
        raise CanBusError(settings, f"no such network interface {channel!r}; {fix}")
    if not up:
        fix = (
            f"bring it up with `sudo ./vcan_setup.sh {channel}`"
            if channel.startswith("vcan")
            else f"bring it up with `sudo ip link set {channel} up type can bitrate BITRATE`"
        )
        raise CanBusError(settings, f"network interface {channel!r} is down; {fix}")


def _explain_os_error(settings: CanBusSettings, error: OSError) -> CanBusError:
    channel = settings.channel
    if error.errno == errno.EAFNOSUPPORT:
        text = f"this kernel has no SocketCAN support (errno 97); {FIX_NO_KERNEL_CAN}"
    elif error.errno in (errno.ENODEV, errno.ENXIO):
        text = f"no such network interface {channel!r}; {FIX_VCAN}"
    elif error.errno == errno.ENETDOWN:
        text = f"network interface {channel!r} is down; {FIX_VCAN}"
    else:
        text = f"could not open the bus: {error}"
    return CanBusError(settings, text.format(channel=channel))


def open_can_bus(settings: CanBusSettings) -> can.BusABC:
    """Open the bus ``settings`` describe; raises :class:`CanBusError` saying why it cannot.

    For ``socketcan`` the kernel support, the channel's existence and its link being up are
    checked first, so a missing ``vcan0`` is an error here and not on the first send.
    """
    try:
        settings.validate()
    except ValueError as error:
        raise CanBusError(settings, f"{getattr(error, 'key', 'settings')}: {error}") from None
    if settings.interface == "socketcan":
        _check_socketcan_channel(settings)
    if settings.interface == "udp_multicast" and settings.receive_own_messages:
        raise CanBusError(
            settings,
            "udp_multicast cannot set receive_own_messages (a sending bus always gets its own "
            "frames back); leave it false",
        )
    try:
        bus = can.Bus(ignore_config=True, **settings.bus_arguments())
    except can.CanInterfaceNotImplementedError as error:
        raise CanBusError(
            settings, f"interface {settings.interface!r} cannot be loaded here: {error}"
        ) from error
    except OSError as error:
        raise _explain_os_error(settings, error) from error
    except can.CanError as error:
        raise CanBusError(settings, f"could not open the bus: {error}") from error
    logger.info("opened CAN bus %s channel %r", settings.interface, settings.channel)
    with _observers_lock:
        observers = list(_observers)
    for observer in observers:
        try:
            observer(settings, bus)
        except Exception:  # noqa: BLE001 - an observer's failure never costs the driver its bus
            logger.exception("CAN bus %s channel %r: an observer of opened buses failed",
                             settings.interface, settings.channel)
    return bus


def observe_opened_buses(observer: BusObserver) -> Callable[[], None]:
    """Call ``observer(settings, bus)`` after every bus :func:`open_can_bus` opens from now on
    (on the opening thread); returns a function that ends it. An observer that raises is logged
    and the bus is returned all the same."""
    with _observers_lock:
        _observers.append(observer)

    def end() -> None:
        with _observers_lock:
            if observer in _observers:
                _observers.remove(observer)

    return end


__all__ = [
    "CanBusError",
    "CanBusSettings",
    "kernel_has_socketcan",
    "network_interface_is_up",
    "observe_opened_buses",
    "open_can_bus",
]
