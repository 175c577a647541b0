"""Register maps: where a Modbus device keeps each value and how its raw words become units.

A drive or BMS is described entirely by settings (a TOML table or a dict), so a new VFD is a
config entry, not code. Each value is a :class:`RegisterSpec`: its address, register table,
width, signedness, word order and scale (engineering unit per raw count).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, TypeVar

from drivers.base import DriverError
from drivers.config import ConfigError, Range, setting, settings_from_mapping


class ExceptionCode(enum.IntEnum):
    """Modbus exception codes (Modbus Application Protocol v1.1b3, section 7)."""

    ILLEGAL_FUNCTION = 0x01
    ILLEGAL_DATA_ADDRESS = 0x02
    ILLEGAL_DATA_VALUE = 0x03
    SERVER_DEVICE_FAILURE = 0x04
    ACKNOWLEDGE = 0x05
    SERVER_DEVICE_BUSY = 0x06
    NEGATIVE_ACKNOWLEDGE = 0x07
    MEMORY_PARITY_ERROR = 0x08
    GATEWAY_PATH_UNAVAILABLE = 0x0A
    GATEWAY_TARGET_FAILED_TO_RESPOND = 0x0B


EXCEPTION_MEANINGS: dict[int, str] = {
    0x01: "illegal function (the device does not support this request on this register)",
    0x02: "illegal data address (no such register, or not writable)",
    0x03: "illegal data value (value out of the range the device accepts)",
    0x04: "server device failure",
    0x05: "acknowledge (long operation in progress)",
    0x06: "server device busy",
    0x07: "negative acknowledge",
    0x08: "memory parity error",
    0x0A: "gateway path unavailable",
    0x0B: "gateway target device failed to respond",
}


class ModbusError(DriverError):
    """Base of the Modbus driver's errors."""


class ModbusLinkError(ModbusError):
    """The link to a Modbus device is down, timed out or answered garbage."""


class ModbusNoAnswerError(ModbusLinkError):
    """No device answered at a unit: a request timed out, or a gateway said its target did not
    answer (exception 0x0B) or that it has no path to it (0x0A)."""

    def __init__(self, message: str, unit: int, endpoint: str, code: int | None = None) -> None:
        self.unit = unit
        self.endpoint = endpoint
        self.code = code
        super().__init__(message)


class RegisterValueError(ModbusError, ValueError):
    """A value that cannot be written to a register: not a finite number."""


class ModbusExceptionError(ModbusError):
    """A Modbus device answered a request with an exception response."""

    def __init__(
        self, device: str, register: str, address: int, code: int, request: str
    ) -> None:
        self.device = device
        self.register = register
        self.address = address
        self.code = code
        self.request = request
        meaning = EXCEPTION_MEANINGS.get(code, "unknown exception code")
        self.meaning = meaning
        super().__init__(
            f"{device}: {request} of register {register!r} at address {address} refused "
            f"with Modbus exception {code:#04x}: {meaning}"
        )


Table = Literal["holding", "input"]


@dataclass(frozen=True)
class RegisterSpec:
    """One value in a device's register space.

    ``scale`` is the unit (rpm, V, A, ...) per raw count: ``value = raw * scale + offset``.
    ``word_order`` says which 16-bit word of a 32-bit value comes first ("big": high word first).
    """

    address: int = setting(doc="its protocol address, from 0 (as sent in the request: holding register 40001 is 0); 0 .. 65535, 0 .. 65534 for 32 bits")
    table: Table = setting("holding", doc="`holding` (read with function 3, written with 6 or 16) or `input` (read with function 4, never written)")
    width: Literal[16, 32] = setting(16, unit="bit", doc="16: one register; 32: two registers in a row")
    signed: bool = setting(False, doc="a two's complement value")
    word_order: Literal["big", "little"] = setting("big", doc="of a 32-bit value: `big` high word first, `little` low word first")
    scale: float = setting(1.0, doc="units (rpm, %, V, A, °C, as its name says) per raw count: value = raw × `scale` + `offset`; not 0")
    offset: float = setting(0.0, doc="added to the scaled raw count")
    writable: bool = setting(False, doc="the host writes it (`control` and `setpoint` must be; an `input` register cannot be)")

    def validate(self) -> None:
        if self.table not in ("holding", "input"):
            raise ValueError(f"table: {self.table!r} is not 'holding' or 'input'")
        if self.width not in (16, 32) or isinstance(self.width, bool):
            raise ValueError(f"width: {self.width!r} is not 16 or 32")
        if self.word_order not in ("big", "little"):
            raise ValueError(f"word_order: {self.word_order!r} is not 'big' or 'little'")
        for name in ("signed", "writable"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: {getattr(self, name)!r} is not true or false")
        highest = 0xFFFF - (self.width // 16 - 1)
        if not _is_integer(self.address) or not 0 <= self.address <= highest:
            raise ValueError(
                f"address: {self.address!r} outside 0..{highest} for a {self.width}-bit value"
            )
        for name in ("scale", "offset"):
            value = getattr(self, name)
            if not _is_number(value) or not math.isfinite(value):
                raise ValueError(f"{name}: {value!r} is not a finite number")
        if self.scale == 0:
            raise ValueError("scale must not be 0")
        low, high = self.raw_range()
        if not (math.isfinite(low * self.scale + self.offset) and math.isfinite(high * self.scale + self.offset)):
            raise ValueError(
                f"scale: {self.scale!r} with offset {self.offset!r} takes the register's range "
                f"({low}..{high}) beyond floating point"
            )
        if self.writable and self.table == "input":
            raise ValueError("input registers cannot be writable")

    def describe(self) -> str:
        """The register as errors name it: table, address, width, sign, word order."""
        kind = f"{self.width}-bit{' signed' if self.signed else ''}"
        if self.width == 32:
            kind += ", low word first" if self.word_order == "little" else ", high word first"
        return f"{self.table} register at address {self.address} ({kind})"

    @property
    def count(self) -> int:
        """How many 16-bit registers the value occupies."""
        return self.width // 16

    def raw_range(self) -> tuple[int, int]:
        """The smallest and largest raw integer the register can hold."""
        bits = self.width
        if self.signed:
            return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        return 0, (1 << bits) - 1

    def decode_raw(self, words: Sequence[int]) -> int:
        """Raw integer from this register's words (as read from the device).

        :class:`ModbusLinkError` (the device answered garbage) when they are not ``count``
        integers of 0..0xFFFF.
        """
        if not isinstance(words, (list, tuple)) or len(words) != self.count:
            got = f"{len(words)}" if isinstance(words, (list, tuple)) else repr(words)
            raise ModbusLinkError(f"{self.describe()}: expected {self.count} words, got {got}")
        for word in words:
            if not _is_integer(word) or not 0 <= word <= 0xFFFF:
                raise ModbusLinkError(f"{self.describe()}: {word!r} is not a 16-bit register word (0..65535)")
        ordered = list(words) if self.word_order == "big" else list(reversed(words))
        raw = 0
        for word in ordered:
            raw = (raw << 16) | (word & 0xFFFF)
        if self.signed and raw >= 1 << (self.width - 1):
            raw -= 1 << self.width
        return raw

    def encode_raw(self, raw: int) -> list[int]:
        """Words to write for a raw integer; saturates at the register's range.

        :class:`RegisterValueError` when ``raw`` is not an integer.
        """
        if not _is_integer(raw):
            raise RegisterValueError(f"{self.describe()}: cannot write {raw!r}: not an integer")
        low, high = self.raw_range()
        raw = min(max(int(raw), low), high) & ((1 << self.width) - 1)
        words = [(raw >> (16 * index)) & 0xFFFF for index in reversed(range(self.count))]
        return words if self.word_order == "big" else list(reversed(words))

    def decode(self, words: Sequence[int]) -> float:
        """Engineering value from this register's words."""
        return self.decode_raw(words) * self.scale + self.offset

    def encode(self, value: float) -> list[int]:
        """Words for an engineering value (rounded to the nearest count, saturated).

        :class:`RegisterValueError` when ``value`` is not a finite number.
        """
        if not _is_number(value) or (isinstance(value, float) and not math.isfinite(value)):
            raise RegisterValueError(f"{self.describe()}: cannot write {value!r}: not a finite number")
        try:
            number = float(value)
        except OverflowError:  # an integer beyond floating point
            number = math.inf if value > 0 else -math.inf
        counts = (number - self.offset) / self.scale
        if not math.isfinite(counts):  # beyond floating point once scaled: saturate
            low, high = self.raw_range()
            return self.encode_raw(high if counts > 0 else low)
        return self.encode_raw(round(counts))


def _is_integer(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclass(frozen=True)
class DriveRegisterMap:
    """Where a velocity drive keeps its control word, setpoint, actual speed and status.

    ``setpoint`` and ``actual`` scale to rpm. The control word's bits and the status word's bits
    are given by number; ``fault_texts`` maps a fault code (a string, TOML keys being strings:
    decimal, or hexadecimal with ``0x``) to a text a person can read.
    """

    RANGES: ClassVar[dict[str, Range]] = {
        name: Range(0, 15) for name in (
            "control_enable_bit", "control_quick_stop_bit", "control_fault_reset_bit",
            "status_enabled_bit", "status_quick_stop_bit", "status_fault_bit",
        )
    } | {"sto_fault_code": Range(1, 0xFFFF)}

    control: RegisterSpec = setting(RegisterSpec(address=0, writable=True), doc="the control word (its bits below), written every exchange; a writable holding register")
    setpoint: RegisterSpec = setting(RegisterSpec(address=1, signed=True, writable=True), doc="the velocity setpoint, scaled to rpm, written every exchange; a writable holding register; right after `control`, both go in one write (function 16)")
    actual: RegisterSpec = setting(RegisterSpec(address=10, width=32, signed=True, scale=0.01), doc="the actual speed, scaled to rpm")
    status: RegisterSpec = setting(RegisterSpec(address=12), doc="the status word (its bits below)")
    fault_code: RegisterSpec = setting(RegisterSpec(address=13), doc="the fault code, shown with its `fault_texts` text while the status word's fault bit is set")
    control_enable_bit: int = setting(0, doc="set in the control word while the drive is wanted enabled, and in a quick stop")
    control_quick_stop_bit: int = setting(2, doc="set in the control word (with the enable bit) for a quick stop")
    control_fault_reset_bit: int = setting(7, doc="a fault reset writes a control word with only this bit set; the next word clears it (an edge)")
    status_enabled_bit: int = setting(0, doc="set in the status word: the drive is enabled (ENABLED; clear while the host wants it enabled: ENABLING)")
    status_quick_stop_bit: int = setting(2, doc="set in the status word: the drive is in quick stop (QUICK_STOP, before the enabled bit)")
    status_fault_bit: int = setting(3, doc="set in the status word: the drive has a fault (FAULT, before every other bit), its code in `fault_code`")
    fault_texts: dict[str, str] = setting(factory=dict, doc='fault code to the text a person reads, e.g. `{ "0x2310" = "overcurrent" }`; the codes are strings (TOML keys are), decimal or hexadecimal with `0x`')
    sto_fault_code: int | None = setting(None, doc="the fault code with which the drive reports Safe Torque Off (its maker's: 0x5091 on ABB ACS580 / ACS880); the driver then says `STO active: drive cannot enable`; absent: told apart from no other fault")

    def validate(self) -> None:
        for name in ("control", "setpoint"):
            spec: RegisterSpec = getattr(self, name)
            if spec.table != "holding" or not spec.writable:
                raise ValueError(f"{name}: must be a writable holding register")
        self.fault_text_by_code()
        check_no_overlap(self.named_registers())

    def fault_text_by_code(self) -> dict[int, str]:
        """``fault_texts`` keyed by integer code; ValueError naming a key that is not a number."""
        by_code: dict[int, str] = {}
        for key, text in self.fault_texts.items():
            try:
                by_code[int(key, 0)] = text
            except (TypeError, ValueError):
                raise ValueError(
                    f"fault_texts: key {key!r} is not a fault code (decimal, or hex with 0x)"
                ) from None
        return by_code

    def named_registers(self) -> dict[str, RegisterSpec]:
        """The map's registers by name."""
        return {
            "control": self.control,
            "setpoint": self.setpoint,
            "actual": self.actual,
            "status": self.status,
            "fault_code": self.fault_code,
        }


@dataclass(frozen=True)
class ServoRegisterMap:
    """Where a position servo keeps its control word, target and actual position, profile and status.

    Positions are the drive's position counts (``scale``: counts per raw register count, 1 for
    most drives); the drive's ``units`` table turns them into degrees, radians or metres. The
    profile registers, where the map has them, take counts per second and per second squared.
    A status bit given as absent (``homing_required_bit``, ...) is one the drive does not have:
    the driver then reads that flag as unknown (None), never as false.
    """

    RANGES: ClassVar[dict[str, Range]] = {
        name: Range(0, 15) for name in (
            "control_enable_bit", "control_quick_stop_bit", "control_fault_reset_bit",
            "status_enabled_bit", "status_quick_stop_bit", "status_fault_bit", "status_in_position_bit",
            "status_following_error_bit", "status_homing_required_bit", "status_homed_bit",
            "status_positive_limit_bit", "status_negative_limit_bit",
        )
    } | {"sto_fault_code": Range(1, 0xFFFF)}

    control: RegisterSpec = setting(RegisterSpec(address=0, writable=True), doc="the control word (its bits below), written every exchange; a writable holding register")
    target: RegisterSpec = setting(RegisterSpec(address=1, width=32, signed=True, writable=True), doc="the position setpoint in position counts, written every exchange while the drive is enabled (else the actual position: it holds where it is); a writable holding register")
    profile_velocity: RegisterSpec | None = setting(None, doc="the profile velocity in counts/s, written when it changes; a writable holding register; absent: the drive keeps its own")
    profile_acceleration: RegisterSpec | None = setting(None, doc="the profile acceleration (and deceleration) in counts/s², written when it changes; a writable holding register; absent: the drive keeps its own")
    actual_position: RegisterSpec = setting(RegisterSpec(address=10, width=32, signed=True), doc="the actual position in position counts")
    status: RegisterSpec = setting(RegisterSpec(address=12), doc="the status word (its bits below)")
    fault_code: RegisterSpec = setting(RegisterSpec(address=13), doc="the fault code, shown with its `fault_texts` text while the status word's fault bit is set")
    actual_velocity: RegisterSpec | None = setting(None, doc="the actual motor speed, scaled to rpm; absent: `actual_velocity` is refused (a position drive need not report it)")
    control_enable_bit: int = setting(0, doc="set in the control word while the drive is wanted enabled, and in a quick stop")
    control_quick_stop_bit: int = setting(2, doc="set in the control word (with the enable bit) for a quick stop")
    control_fault_reset_bit: int = setting(7, doc="a fault reset writes a control word with only this bit set; the next word clears it (an edge)")
    status_enabled_bit: int = setting(0, doc="set: the power stage is on and the axis follows its target")
    status_quick_stop_bit: int = setting(2, doc="set: the drive is in quick stop")
    status_fault_bit: int = setting(3, doc="set: the drive has a fault (FAULT, before every other bit), its code in `fault_code`")
    status_in_position_bit: int = setting(4, doc="set: the axis stands at its target, within the drive's position window")
    status_following_error_bit: int = setting(5, doc="set: the axis lags its profile by more than the drive's following-error window")
    status_homing_required_bit: int | None = setting(None, doc="set: the drive's position is not referenced (homing required); absent: the drive has no such bit")
    status_homed_bit: int | None = setting(None, doc="set: homing done, the position is referenced; absent: the drive has no such bit")
    status_positive_limit_bit: int | None = setting(None, doc="set: the positive limit switch is active (the drive moves only away from it); absent: no such input")
    status_negative_limit_bit: int | None = setting(None, doc="set: the negative limit switch is active; absent: no such input")
    fault_texts: dict[str, str] = setting(factory=dict, doc='fault code to the text a person reads, e.g. `{ "0x8611" = "following error" }`; the codes are strings (TOML keys are), decimal or hexadecimal with `0x`')
    sto_fault_code: int | None = setting(None, doc="the fault code with which the servo reports Safe Torque Off (its maker's); the driver then says `STO active: drive cannot enable`; absent: told apart from no other fault")

    def validate(self) -> None:
        for name in ("control", "target", "profile_velocity", "profile_acceleration"):
            spec: RegisterSpec | None = getattr(self, name)
            if spec is not None and (spec.table != "holding" or not spec.writable):
                raise ValueError(f"{name}: must be a writable holding register")
        control_bits = [self.control_enable_bit, self.control_quick_stop_bit, self.control_fault_reset_bit]
        if len(set(control_bits)) != len(control_bits):
            raise ValueError(f"control bits: enable, quick stop and fault reset need bits of their own, got {control_bits}")
        status_bits = {name: getattr(self, name) for name in self.RANGES if name.startswith("status_")}
        taken: dict[int, str] = {}
        for name, bit in status_bits.items():
            if bit is None:
                continue
            if bit in taken:
                raise _bit_error(name, f"bit {bit} is {taken[bit]}'s too")
            taken[bit] = name
        self.fault_text_by_code()
        check_no_overlap(self.named_registers())

    def fault_text_by_code(self) -> dict[int, str]:
        """``fault_texts`` keyed by integer code; ValueError naming a key that is not a number."""
        return DriveRegisterMap.fault_text_by_code(self)  # type: ignore[arg-type]

    def named_registers(self) -> dict[str, RegisterSpec]:
        """The map's registers by name (those the map has)."""
        registers = {
            "control": self.control,
            "target": self.target,
            "profile_velocity": self.profile_velocity,
            "profile_acceleration": self.profile_acceleration,
            "actual_position": self.actual_position,
            "status": self.status,
            "fault_code": self.fault_code,
            "actual_velocity": self.actual_velocity,
        }
        return {name: spec for name, spec in registers.items() if spec is not None}


def _bit_error(key: str, message: str) -> ValueError:
    error = ValueError(message)
    error.key = key  # type: ignore[attr-defined]  # named in the ConfigError
    return error


@dataclass(frozen=True)
class BatteryRegisterMap:
    """Where a BMS keeps state of charge (%), voltage (V), current (A, + = discharging), temperature (°C)."""

    state_of_charge: RegisterSpec = setting(RegisterSpec(address=0, table="input", scale=0.1), doc="the state of charge, scaled to %")
    voltage: RegisterSpec = setting(RegisterSpec(address=1, table="input", scale=0.01), doc="the pack voltage, scaled to V")
    current: RegisterSpec = setting(RegisterSpec(address=2, table="input", signed=True, scale=0.01), doc="the pack current, scaled to A, positive while discharging")
    temperature: RegisterSpec = setting(RegisterSpec(address=3, table="input", signed=True, scale=0.1), doc="the pack temperature, scaled to °C")

    def validate(self) -> None:
        check_no_overlap(self.named_registers())

    def named_registers(self) -> dict[str, RegisterSpec]:
        """The map's registers by name."""
        return {
            "state_of_charge": self.state_of_charge,
            "voltage": self.voltage,
            "current": self.current,
            "temperature": self.temperature,
        }


def check_no_overlap(registers: dict[str, RegisterSpec]) -> None:
    """Raise ValueError when two named registers share an address in one table."""
    owner: dict[tuple[str, int], str] = {}
    for name, spec in registers.items():
        for address in range(spec.address, spec.address + spec.count):
            other = owner.setdefault((spec.table, address), name)
            if other != name:
                raise ValueError(
                    f"{name} and {other} overlap at {spec.table} register {address}"
                )


@dataclass(frozen=True)
class ReadSpan:
    """One read request covering several named registers of one table."""

    table: Table
    address: int
    count: int
    names: tuple[str, ...]


def plan_reads(
    registers: dict[str, RegisterSpec], names: Iterable[str], max_gap: int = 0, max_count: int = 120
) -> list[ReadSpan]:
    """Group registers into as few read requests as possible.

    Registers closer than ``max_gap`` unmapped addresses share a request; 0 (the default) merges
    only adjacent ones, since many devices refuse reads that touch an unmapped address.
    """
    spans: list[ReadSpan] = []
    by_table: dict[str, list[str]] = {}
    for name in names:
        by_table.setdefault(registers[name].table, []).append(name)
    for table, table_names in by_table.items():
        table_names.sort(key=lambda name: registers[name].address)
        start = end = -1
        members: list[str] = []
        for name in table_names:
            spec = registers[name]
            spec_end = spec.address + spec.count
            if members and spec.address - end <= max_gap and spec_end - start <= max_count:
                end = max(end, spec_end)
                members.append(name)
                continue
            if members:
                spans.append(ReadSpan(table, start, end - start, tuple(members)))  # type: ignore[arg-type]
            start, end, members = spec.address, spec_end, [name]
        if members:
            spans.append(ReadSpan(table, start, end - start, tuple(members)))  # type: ignore[arg-type]
    return spans


MapT = TypeVar("MapT", DriveRegisterMap, ServoRegisterMap, BatteryRegisterMap)


def register_map_from_config(config: Mapping[str, Any], table: str, map_type: type[MapT], where: str) -> MapT:
    """The register map of cart table ``[table]`` (its ``registers``), read as the cart reads it.

    ``where`` starts every error (a file name, or the simulator the table is for); a table with
    no ``registers`` gets ``map_type``'s defaults, as the cart's settings do.
    """
    section = config.get(table)
    if not isinstance(section, Mapping):
        tables = ", ".join(f"[{name}]" for name, value in config.items() if isinstance(value, Mapping)) or "none"
        raise ConfigError(where, None, f"names cart table [{table}], which the config does not have (its tables: {tables})")
    return settings_from_mapping(map_type, section.get("registers"), f"{where}: {table}.registers")
