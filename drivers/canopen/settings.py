"""Settings of the CANopen network, CiA 402 drives and the CANopen battery.

Frozen dataclasses read by :func:`drivers.config.settings_from_mapping`, so a configuration
file passes its tables straight in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from drivers.canbus import CanBusSettings


def packaged_eds(name: str) -> str:
    """The path of an EDS file shipped in ``drivers/canopen/data``."""
    return str(resources.files("drivers.canopen") / "data" / name)


DRIVE_EDS = "cia402_velocity_drive.eds"
BMS_EDS = "ladder_bms.eds"


class _RangeError(ValueError):
    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key


def _check_node_id(key: str, value: int) -> None:
    if not 1 <= value <= 127:
        raise _RangeError(key, f"node id must be 1..127, got {value}")


def _check_positive(key: str, value: float) -> None:
    if value <= 0:
        raise _RangeError(key, f"must be positive, got {value}")


@dataclass(frozen=True)
class CanOpenNetworkSettings:
    """One CAN network: the bus to open and what the controller itself produces on it."""

    bus: CanBusSettings = field(default_factory=CanBusSettings)
    controller_node_id: int = 127  # the heartbeat the drives consume (0x1016) comes from this id
    controller_heartbeat_ms: int = 100  # 0: the controller sends no heartbeat

    def validate(self) -> None:
        _check_node_id("controller_node_id", self.controller_node_id)
        if self.controller_heartbeat_ms < 0 or self.controller_heartbeat_ms > 0xFFFF:
            raise _RangeError(
                "controller_heartbeat_ms", f"must be 0..65535, got {self.controller_heartbeat_ms}"
            )


@dataclass(frozen=True)
class Cia402DriveSettings:
    """A CiA 402 drive in profile velocity mode on a :class:`CanOpenNetwork`."""

    node_id: int
    name: str = ""  # empty: "node <id>"
    eds_path: str | None = None  # None: the generic EDS shipped with the simulated drive
    heartbeat_period_ms: int = 100  # written to the drive's 0x1017
    heartbeat_timeout_ms: int | None = None  # None: 1.5 heartbeat periods
    controller_heartbeat_timeout_ms: int = 500  # written to the drive's 0x1016; 0: not watched
    velocity_units_per_rpm: float = 1.0  # 0x60FF / 0x606C units per motor rpm
    mode_of_operation: int = 3  # 0x6060: 3 profile velocity (9 cyclic synchronous velocity)
    rpdo_number: int = 1  # which RPDO / TPDO (1..4) carry the cyclic data
    tpdo_number: int = 1
    boot_timeout_s: float = 2.0
    sdo_timeout_s: float = 0.3
    close_timeout_s: float = 0.5
    recovery_retry_s: float = 1.0

    def validate(self) -> None:
        _check_node_id("node_id", self.node_id)
        if not 1 <= self.heartbeat_period_ms <= 0xFFFF:
            raise _RangeError(
                "heartbeat_period_ms", f"must be 1..65535, got {self.heartbeat_period_ms}"
            )
        if self.heartbeat_timeout_ms is not None and (
            self.heartbeat_timeout_ms <= self.heartbeat_period_ms
        ):
            raise _RangeError(
                "heartbeat_timeout_ms",
                f"must exceed heartbeat_period_ms ({self.heartbeat_period_ms}), "
                f"got {self.heartbeat_timeout_ms}",
            )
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
        for key in ("boot_timeout_s", "sdo_timeout_s", "close_timeout_s", "recovery_retry_s"):
            _check_positive(key, getattr(self, key))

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

    node_id: int
    name: str = ""
    eds_path: str | None = None  # None: the EDS of the simulated BMS
    tpdo_number: int = 1
    period_ms: int = 200  # the BMS's event timer; written to its TPDO
    stale_after_ms: int | None = None  # None: three periods without data is offline
    heartbeat_period_ms: int = 0  # 0: the BMS sends no heartbeat
    # Where each measurement lives (16-bit objects) and its scale to SI units.
    state_of_charge_index: int = 0x2000
    voltage_index: int = 0x2001
    current_index: int = 0x2002
    temperature_index: int = 0x2003
    state_of_charge_scale: float = 0.1
    voltage_scale: float = 0.01
    current_scale: float = 0.01
    temperature_scale: float = 0.1
    boot_timeout_s: float = 2.0
    sdo_timeout_s: float = 0.3

    def validate(self) -> None:
        _check_node_id("node_id", self.node_id)
        _check_positive("period_ms", self.period_ms)
        if self.stale_after_ms is not None and self.stale_after_ms <= self.period_ms:
            raise _RangeError(
                "stale_after_ms", f"must exceed period_ms ({self.period_ms}), got {self.stale_after_ms}"
            )
        for key in ("boot_timeout_s", "sdo_timeout_s"):
            _check_positive(key, getattr(self, key))

    @property
    def display_name(self) -> str:
        return self.name or f"BMS node {self.node_id}"

    @property
    def eds(self) -> str:
        return self.eds_path or packaged_eds(BMS_EDS)

    @property
    def stale_after_s(self) -> float:
        return (self.stale_after_ms or 3 * self.period_ms) / 1000.0
