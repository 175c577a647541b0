"""Settings of the CANopen network, CiA 402 drives and the CANopen battery.

Frozen dataclasses read by :func:`drivers.config.settings_from_mapping`, so a configuration
file passes its tables straight in.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar
from importlib import resources
from drivers.base import OperatingMode
from drivers.canbus import CanBusSettings
from drivers.canopen.cia402 import AbortConnectionOption
from drivers.config import ConfigError, Range, setting
from drivers.units import DriveUnits, UnitsSettingError


def packaged_eds(name: str) -> str:
    """The path of an EDS file shipped in ``drivers/canopen/data``."""
    return str(resources.files("drivers.canopen") / "data" / name)


DRIVE_EDS = "cia402_velocity_drive.eds"
BMS_EDS = "ladder_bms.eds"
#: How many SYNC send times the network keeps (twice the most ``tpdo_timeout_syncs`` may be).
SYNC_HISTORY = 64
MAX_TPDO_TIMEOUT_SYNCS = SYNC_HISTORY // 2


class Cia402Mode(enum.Enum):
    """The CiA 402 mode a drive runs in (0x6060), which decides what its cyclic PDOs carry.

    Each profile mode has a cyclic synchronous twin with the same objects (its
    :attr:`family`, a :class:`drivers.base.OperatingMode`): there the host's loop sends a new
    target with every SYNC and the drive follows it over the interpolation time period (0x60C2),
    with no profile (ramps) of its own.
    """

    PROFILE_VELOCITY = "velocity"  # 3: target velocity 0x60FF, velocity actual 0x606C
    PROFILE_POSITION = "position"  # 1: target position 0x607A, position actual 0x6064, set-point handshake
    PROFILE_TORQUE = "torque"  # 4: target torque 0x6071, torque actual 0x6077 (per mille of rated torque)
    CYCLIC_POSITION = "cyclic_position"  # 8: 0x607A every SYNC, position actual 0x6064
    CYCLIC_VELOCITY = "cyclic_velocity"  # 9: 0x60FF every SYNC, velocity actual 0x606C
    CYCLIC_TORQUE = "cyclic_torque"  # 10: 0x6071 every SYNC, torque actual 0x6077

    @property
    def number(self) -> int:
        """The value of 0x6060 / 0x6061 for this mode."""
        return NUMBER_OF_MODE_NAME[self.value]

    @property
    def cyclic(self) -> bool:
        """A cyclic synchronous mode: a target every SYNC, 0x60C2 set from the loop's period."""
        return self in _CYCLIC_MODES

    @property
    def family(self) -> OperatingMode:
        """What the drive follows in this mode: the commands and readings it offers."""
        return _FAMILY[self]


_CYCLIC_MODES = frozenset({Cia402Mode.CYCLIC_POSITION, Cia402Mode.CYCLIC_VELOCITY, Cia402Mode.CYCLIC_TORQUE})
_FAMILY = {
    Cia402Mode.PROFILE_VELOCITY: OperatingMode.VELOCITY,
    Cia402Mode.PROFILE_POSITION: OperatingMode.POSITION,
    Cia402Mode.PROFILE_TORQUE: OperatingMode.TORQUE,
    Cia402Mode.CYCLIC_POSITION: OperatingMode.POSITION,
    Cia402Mode.CYCLIC_VELOCITY: OperatingMode.VELOCITY,
    Cia402Mode.CYCLIC_TORQUE: OperatingMode.TORQUE,
}

#: 0x6060 values accepted in ``mode_of_operation``, and the mode each selects.
MODE_OF_NUMBER: dict[int, Cia402Mode] = {
    1: Cia402Mode.PROFILE_POSITION,
    3: Cia402Mode.PROFILE_VELOCITY,
    4: Cia402Mode.PROFILE_TORQUE,
    8: Cia402Mode.CYCLIC_POSITION,  # cyclic synchronous position
    9: Cia402Mode.CYCLIC_VELOCITY,  # cyclic synchronous velocity
    10: Cia402Mode.CYCLIC_TORQUE,  # cyclic synchronous torque
}
#: The 0x6060 value written for a mode given by name.
NUMBER_OF_MODE_NAME: dict[str, int] = {mode.value: number for number, mode in MODE_OF_NUMBER.items()}
#: 0x6060 value of homing mode: entered by ``start_homing()``, never configured as the mode.
HOMING_MODE = 6
#: Homing methods (0x6098) the driver knows by name, for messages (CiA 402 part 2, homing mode).
HOMING_METHOD_NAMES: dict[int, str] = {
    17: "negative limit switch",
    18: "positive limit switch",
    19: "positive home switch, falling edge",
    20: "positive home switch, rising edge",
    21: "negative home switch, falling edge",
    22: "negative home switch, rising edge",
    33: "index pulse, negative direction",
    34: "index pulse, positive direction",
    35: "current position",
    37: "current position",
}
#: 0x60C2:02 (interpolation time index, a power of ten of seconds) in the order the driver tries
#: them: milliseconds first (some drives accept only -3), then finer, then coarser.
_INTERPOLATION_INDICES = (-3, -4, -5, -6, -2, -1, 0)


class _RangeError(ValueError):
    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key


def _check_node_id(key: str, value: int) -> None:
    if not 1 <= value <= 127:
        raise _RangeError(key, f"node id must be 1..127, got {value}")


def _mode_number(mode: int | str) -> int:
    if isinstance(mode, str) and mode in NUMBER_OF_MODE_NAME:
        return NUMBER_OF_MODE_NAME[mode]
    if isinstance(mode, int) and not isinstance(mode, bool) and mode in MODE_OF_NUMBER:
        return mode
    hint = "; homing (6) is not a mode to run in: start it with start_homing()" if mode == HOMING_MODE else ""
    raise _RangeError(
        "mode_of_operation",
        "must be 3 or 'velocity' (profile velocity), 1 or 'position' (profile position), 4 or "
        "'torque' (profile torque), 8 or 'cyclic_position', 9 or 'cyclic_velocity', 10 or "
        f"'cyclic_torque' (cyclic synchronous position, velocity, torque); got {mode!r}{hint}",
    )


def _check_sdo_tries(value: int) -> None:
    if not 1 <= value <= 10:
        raise _RangeError("sdo_tries", f"must be 1..10 tries, got {value}")


def interpolation_time_period(period_s: float) -> tuple[int, int]:
    """0x60C2 for a period: (sub 1 value, UNSIGNED8; sub 2 index, INTEGER8), value x 10^index s.

    Milliseconds (index -3) when they state the period exactly (20 ms is (20, -3)), else the
    first exact index of finer then coarser ones (else the nearest); a period no pair states
    within 1 % is a ValueError.
    """
    best: tuple[float, int, int] | None = None
    for index in _INTERPOLATION_INDICES:
        value = round(period_s / 10.0**index)
        if not 1 <= value <= 0xFF:
            continue
        error = abs(value * 10.0**index - period_s) / period_s
        if error < 1e-9:
            return value, index
        if best is None or error < best[0]:
            best = (error, value, index)
    if best is None or best[0] > 0.01:
        raise ValueError(
            f"a period of {period_s * 1000:g} ms cannot be written to 0x60C2 (value 1..255 x 10^index s, "
            f"index {min(_INTERPOLATION_INDICES)}..{max(_INTERPOLATION_INDICES)})"
        )
    return best[1], best[2]


def _check_positive(key: str, value: float) -> None:
    if value <= 0:
        raise _RangeError(key, f"must be positive, got {value}")


def _check_unsigned32(settings: object, *keys: str) -> None:
    for key in keys:
        value = getattr(settings, key)
        if value is not None and not 0 <= value <= 0xFFFF_FFFF:
            raise _RangeError(key, f"must be an UNSIGNED32 (0..0xFFFFFFFF), got {value}")


def _check_heartbeat(period_ms: int, timeout_ms: int | None, minimum_period: int) -> None:
    if not minimum_period <= period_ms <= 0xFFFF:
        raise _RangeError("heartbeat_period_ms", f"must be {minimum_period}..65535, got {period_ms}")
    if timeout_ms is not None and period_ms == 0:
        raise _RangeError(
            "heartbeat_timeout_ms", f"needs a heartbeat (heartbeat_period_ms is 0), got {timeout_ms}"
        )
    if timeout_ms is not None and timeout_ms <= period_ms:
        raise _RangeError(
            "heartbeat_timeout_ms",
            f"must exceed heartbeat_period_ms ({period_ms}), got {timeout_ms}",
        )


@dataclass(frozen=True)
class CanOpenNetworkSettings:
    """One CAN network: the bus to open and what the controller itself produces on it."""

    RANGES: ClassVar[dict[str, Range]] = {
        "controller_node_id": Range(1, 127), "controller_heartbeat_ms": Range(0, 0xFFFF),
    }

    bus: CanBusSettings = setting(factory=CanBusSettings, doc="the python-can bus to open (`[can.bus]`, rows below)")
    controller_node_id: int = setting(127, doc="the node id of this controller: the heartbeat the drives consume (0x1016) comes from it")
    controller_heartbeat_ms: int = setting(100, unit="ms", doc="the controller's heartbeat period; 0: it sends none")
    sole_nmt_master: bool = setting(False, doc="false: a drive that leaves OPERATIONAL without a boot-up (another NMT master's STOP, a safety controller, a service tool, the drive itself) is lost and restarted only after the cart's `reset_fault()`; true: this controller is the bus's only NMT master, so such a drive is restarted as soon as it is heard")


@dataclass(frozen=True)
class Cia402DriveSettings:
    """A CiA 402 drive on a :class:`CanOpenNetwork`, in profile velocity mode unless told otherwise."""

    RANGES: ClassVar[dict[str, Range]] = {
        "node_id": Range(1, 127), "heartbeat_period_ms": Range(1, 0xFFFF),
        "tpdo_timeout_syncs": Range(1, MAX_TPDO_TIMEOUT_SYNCS), "controller_heartbeat_timeout_ms": Range(0, 0xFFFF),
        "cycle_period_ms": Range(0, minimum_exclusive=True), "mode_switch_timeout_s": Range(0, minimum_exclusive=True),
        "homing_method": Range(-128, 127), "home_offset": Range(-(2**31), 2**31 - 1), "homing_timeout_s": Range(0, minimum_exclusive=True),
        "rpdo_number": Range(1, 4), "tpdo_number": Range(1, 4), "boot_timeout_s": Range(0, minimum_exclusive=True),
        "sdo_timeout_s": Range(0, minimum_exclusive=True), "sdo_tries": Range(1, 10),
        "close_timeout_s": Range(0, minimum_exclusive=True), "recovery_retry_s": Range(0, minimum_exclusive=True),
        "sto_emcy_code": Range(1, 0xFFFF),
    }

    node_id: int = setting(doc="the drive's CANopen node id")
    name: str = setting("", doc='its name in messages and on the dashboard; empty: "node <id>"')
    eds_path: str | None = setting(None, doc="the drive maker's EDS; absent: the generic CiA 402 EDS shipped with the simulated drive")
    heartbeat_period_ms: int = setting(100, unit="ms", doc="written to the drive's 0x1017 (producer heartbeat time)")
    heartbeat_timeout_ms: int | None = setting(None, unit="ms", doc="no heartbeat for this long: the drive is lost; more than `heartbeat_period_ms`; absent: 1.5 periods")
    tpdo_timeout_syncs: int = setting(3, doc="no TPDO for this many SYNCs in a row while OPERATIONAL: the drive is lost")
    vendor_id: int | None = setting(None, doc="an UNSIGNED32, checked against 0x1018:01 before configuring, when given")
    product_code: int | None = setting(None, doc="an UNSIGNED32, checked against 0x1018:02 before configuring, when given")
    controller_heartbeat_timeout_ms: int = setting(500, unit="ms", doc="written to the drive's 0x1016: how long it waits for the controller's heartbeat; 0: not watched")
    velocity_units_per_rpm: float = setting(1.0, doc="0x60FF / 0x606C units per motor rpm; not zero")
    mode_of_operation: int | str = setting(3, doc='0x6060: 3 or `"velocity"` (profile velocity), 1 or `"position"`, 4 or `"torque"`, 8 / 9 / 10 or `"cyclic_position"` / `"cyclic_velocity"` / `"cyclic_torque"` (a target every SYNC; needs `cycle_period_ms`)')
    cycle_period_ms: float | None = setting(None, unit="ms", doc="the SYNC period: the `interval_ms` of the loop that calls `write()` and `send_sync()`; written to 0x60C2 in a cyclic mode (required there), compared with the SYNC period measured on the bus")
    mode_switch_timeout_s: float = setting(2.0, unit="s", doc="a runtime mode switch (`set_mode`, `start_homing`) is given up when 0x6061 does not show the new mode within this time")
    homing_method: int | None = setting(None, doc="0x6098, e.g. 35 / 37 current position, 17 / 18 limit switch, 19-22 home switch; absent: not written")
    homing_speeds: tuple[int, int] | None = setting(None, doc="0x6099:01 switch search, :02 zero search (drive velocity units, each 0..0xFFFFFFFF); absent: not written")
    homing_acceleration: int | None = setting(None, doc="0x609A, an UNSIGNED32 (drive acceleration units); absent: not written")
    home_offset: int | None = setting(None, doc="0x607C (drive position units): the position right after homing; absent: not written")
    homing_timeout_s: float = setting(30.0, unit="s", doc="homing not attained within this time is a homing error")
    units: DriveUnits = setting(factory=DriveUnits, doc="`[units]`: metres / radians at the API (rows below)")
    rpdo_number: int = setting(1, doc="the RPDO (a predefined COB-ID) that carries the cyclic commands")
    tpdo_number: int = setting(1, doc="the TPDO (a predefined COB-ID) that carries the cyclic feedback")
    boot_timeout_s: float = setting(2.0, unit="s", doc="how long `open()` waits for the drive's boot-up")
    sdo_timeout_s: float = setting(0.3, unit="s", doc="how long an SDO request waits for its answer")
    sdo_tries: int = setting(3, doc="an SDO request unanswered within `sdo_timeout_s` is sent again, this often in all")
    close_timeout_s: float = setting(0.5, unit="s", doc="how long `close()` may take to leave the drive disabled")
    recovery_retry_s: float = setting(1.0, unit="s", doc="a lost drive is set up again at most this often")
    sto_emcy_code: int | None = setting(0x8A88, doc="the EMCY code with which the drive reports Safe Torque Off (its maker's: 0x8A88 is Maxon EPOS4's STO error); the driver then says `STO active: drive cannot enable`; absent: told apart from no other fault")
    abort_connection_option: int | str = setting("quick_stop", doc='written to 0x6007 where the EDS has it: what the drive does on its own when it stops hearing this controller (its 0x1016 timeout): `"no_action"` (0), `"fault"` (1), `"disable_voltage"` (2), `"quick_stop"` (3), or a manufacturer-specific value -32768..-1')

    def validate(self) -> None:
        _check_node_id("node_id", self.node_id)
        self.abort_connection_code  # noqa: B018 - raises the _RangeError naming the key
        _check_heartbeat(self.heartbeat_period_ms, self.heartbeat_timeout_ms, minimum_period=1)
        if not 1 <= self.tpdo_timeout_syncs <= MAX_TPDO_TIMEOUT_SYNCS:
            raise _RangeError(
                "tpdo_timeout_syncs",
                f"must be 1..{MAX_TPDO_TIMEOUT_SYNCS} SYNC periods, got {self.tpdo_timeout_syncs}",
            )
        _check_unsigned32(self, "vendor_id", "product_code")
        if not 0 <= self.controller_heartbeat_timeout_ms <= 0xFFFF:
            raise _RangeError(
                "controller_heartbeat_timeout_ms",
                f"must be 0..65535, got {self.controller_heartbeat_timeout_ms}",
            )
        if self.velocity_units_per_rpm == 0:
            raise _RangeError("velocity_units_per_rpm", "must not be zero")
        for key in ("rpdo_number", "tpdo_number"):
            if not 1 <= getattr(self, key) <= 4:
                raise _RangeError(key, f"must be 1..4 (a PDO with a predefined COB-ID), got {getattr(self, key)}")
        for key in ("boot_timeout_s", "sdo_timeout_s", "close_timeout_s", "recovery_retry_s",
                    "mode_switch_timeout_s", "homing_timeout_s"):
            _check_positive(key, getattr(self, key))
        _check_sdo_tries(self.sdo_tries)
        mode = MODE_OF_NUMBER[_mode_number(self.mode_of_operation)]
        if self.cycle_period_ms is not None:
            _check_positive("cycle_period_ms", self.cycle_period_ms)
            try:
                interpolation_time_period(self.cycle_period_ms / 1000.0)
            except ValueError as error:
                raise _RangeError("cycle_period_ms", str(error)) from None
        elif mode.cyclic:
            raise _RangeError(
                "cycle_period_ms",
                f"is needed in mode_of_operation {self.mode_of_operation!r} (cyclic synchronous): "
                "set it to the interval_ms of the loop that calls write() and send_sync()",
            )
        if self.homing_method is not None and not -128 <= self.homing_method <= 127:
            raise _RangeError("homing_method", f"must be an INTEGER8 (-128..127), got {self.homing_method}")
        if self.home_offset is not None and not -(2**31) <= self.home_offset < 2**31:
            raise _RangeError("home_offset", f"must be an INTEGER32, got {self.home_offset}")
        for key, values in (("homing_speeds", self.homing_speeds or ()),
                            ("homing_acceleration", (self.homing_acceleration,))):
            for value in values:
                if value is not None and not 0 <= value <= 0xFFFF_FFFF:
                    raise _RangeError(key, f"must be an UNSIGNED32 (0..0xFFFFFFFF), got {value}")
        try:
            self.units.validate()
        except UnitsSettingError as error:
            raise _RangeError(f"units.{error.key}", str(error)) from None

    @property
    def abort_connection_code(self) -> int:
        """The INTEGER16 written to 0x6007; a _RangeError naming the key if the setting is bad."""
        option = self.abort_connection_option
        names = {member.name.lower(): int(member) for member in AbortConnectionOption}
        if isinstance(option, str):
            if option not in names:
                raise _RangeError("abort_connection_option", f"must be one of {', '.join(names)} (or -32768..3), got {option!r}")
            return names[option]
        if isinstance(option, bool) or not isinstance(option, int) or not -32768 <= option <= 3:
            raise _RangeError("abort_connection_option", f"must be one of {', '.join(names)} or -32768..3, got {option!r}")
        return option

    @property
    def mode_number(self) -> int:
        """The value written to 0x6060 (modes of operation); ValueError naming the key if bad."""
        return _mode_number(self.mode_of_operation)

    @property
    def operating_mode(self) -> OperatingMode:
        """What the drive follows, which decides the objects its cyclic PDOs carry."""
        return MODE_OF_NUMBER[self.mode_number].family

    @property
    def cia402_mode(self) -> Cia402Mode:
        """The CiA 402 mode written to 0x6060 (profile or cyclic synchronous)."""
        return MODE_OF_NUMBER[self.mode_number]

    @property
    def display_name(self) -> str:
        return self.name or f"node {self.node_id}"

    @property
    def heartbeat_timeout_s(self) -> float:
        timeout_ms = self.heartbeat_timeout_ms or self.heartbeat_period_ms * 1.5
        return timeout_ms / 1000.0

    @property
    def eds(self) -> str:
        return self.eds_path or packaged_eds(DRIVE_EDS)


@dataclass(frozen=True)
class CanOpenBatterySettings:
    """A BMS that sends its measurements on one TPDO (event timer), read by a slow loop."""

    RANGES: ClassVar[dict[str, Range]] = {
        "node_id": Range(1, 127), "tpdo_number": Range(1, 4), "period_ms": Range(0, minimum_exclusive=True),
        "heartbeat_period_ms": Range(0, 0xFFFF), "boot_timeout_s": Range(0, minimum_exclusive=True), "sdo_timeout_s": Range(0, minimum_exclusive=True),
        "sdo_tries": Range(1, 10), "recovery_retry_s": Range(0, minimum_exclusive=True),
    }

    node_id: int = setting(doc="the BMS's CANopen node id")
    name: str = setting("", doc='its name in messages and on the dashboard; empty: "BMS node <id>"')
    eds_path: str | None = setting(None, doc="the BMS maker's EDS; absent: the EDS of the simulated BMS")
    tpdo_number: int = setting(1, doc="the TPDO that carries the measurements")
    period_ms: int = setting(200, unit="ms", doc="the BMS's event timer, written to its TPDO")
    stale_after_ms: int | None = setting(None, unit="ms", doc="no measurement for this long: offline; more than `period_ms`; absent: three periods")
    heartbeat_period_ms: int = setting(0, unit="ms", doc="written to its 0x1017; 0: the BMS sends no heartbeat (only its boot-ups are watched)")
    heartbeat_timeout_ms: int | None = setting(None, unit="ms", doc="no heartbeat for this long: offline; more than `heartbeat_period_ms`; absent: 1.5 periods")
    device_type: int | None = setting(None, doc="an UNSIGNED32, checked against the whole of 0x1000 before configuring, when given")
    vendor_id: int | None = setting(None, doc="an UNSIGNED32, checked against 0x1018:01, when given")
    product_code: int | None = setting(None, doc="an UNSIGNED32, checked against 0x1018:02, when given")
    state_of_charge_index: int = setting(0x2000, doc="the 16-bit object holding the state of charge")
    voltage_index: int = setting(0x2001, doc="the 16-bit object holding the voltage")
    current_index: int = setting(0x2002, doc="the 16-bit object holding the current")
    temperature_index: int = setting(0x2003, doc="the 16-bit object holding the temperature")
    state_of_charge_scale: float = setting(0.1, doc="% per unit of the state of charge object")
    voltage_scale: float = setting(0.01, doc="V per unit of the voltage object")
    current_scale: float = setting(0.01, doc="A per unit of the current object")
    temperature_scale: float = setting(0.1, doc="°C per unit of the temperature object")
    boot_timeout_s: float = setting(2.0, unit="s", doc="how long `open()` waits for the BMS's boot-up")
    sdo_timeout_s: float = setting(0.3, unit="s", doc="how long an SDO request waits for its answer")
    sdo_tries: int = setting(3, doc="an SDO request unanswered within `sdo_timeout_s` is sent again, this often in all")
    recovery_retry_s: float = setting(1.0, unit="s", doc="a lost BMS is set up again at most this often")

    def validate(self) -> None:
        _check_node_id("node_id", self.node_id)
        _check_positive("period_ms", self.period_ms)
        if self.stale_after_ms is not None and self.stale_after_ms <= self.period_ms:
            raise _RangeError(
                "stale_after_ms", f"must exceed period_ms ({self.period_ms}), got {self.stale_after_ms}"
            )
        _check_heartbeat(self.heartbeat_period_ms, self.heartbeat_timeout_ms, minimum_period=0)
        _check_unsigned32(self, "device_type", "vendor_id", "product_code")
        for key in ("boot_timeout_s", "sdo_timeout_s", "recovery_retry_s"):
            _check_positive(key, getattr(self, key))
        _check_sdo_tries(self.sdo_tries)

    @property
    def display_name(self) -> str:
        return self.name or f"BMS node {self.node_id}"

    @property
    def eds(self) -> str:
        return self.eds_path or packaged_eds(BMS_EDS)

    @property
    def stale_after_s(self) -> float:
        return (self.stale_after_ms or 3 * self.period_ms) / 1000.0

    @property
    def heartbeat_timeout_s(self) -> float | None:
        """None when the BMS sends no heartbeat (then only its boot-ups are watched)."""
        if not self.heartbeat_period_ms:
            return None
        return (self.heartbeat_timeout_ms or self.heartbeat_period_ms * 1.5) / 1000.0


#: The tables of a cart's config these settings read, in the order the plugin guide shows them.
KEY_TABLES = (
    ("`[can]`", CanOpenNetworkSettings),
    ("`[can.bus]`", CanBusSettings),
    ("drive", Cia402DriveSettings),
    ("drive `.units`", DriveUnits),
    ("battery", CanOpenBatterySettings),
)


def check_node_ids(network: CanOpenNetworkSettings, nodes: Mapping[str, int], source: str) -> None:
    """Refuse two nodes of one CAN network on one node id, and a node on the controller's own id
    (their SDO, PDO, EMCY and heartbeat COB-IDs would be shared): a ConfigError naming the tables.
    ``nodes``: table name -> node id, for the devices on ``network``."""
    taken: dict[int, str] = {network.controller_node_id: "can.controller_node_id (this controller)"}
    for table, node_id in nodes.items():
        if node_id in taken:
            raise ConfigError(f"{source}: {table}", "node_id",
                              f"{node_id} is {taken[node_id]}'s too: the nodes of one CAN bus need ids of their own")
        taken[node_id] = f"[{table}]"
