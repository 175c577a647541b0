"""Units at a drive's API edge: the ``[units]`` table and the scaled commands and readings it gives.

A drive counts in its own units: position counts and motor rpm. :class:`DriveUnits` says how
those relate to the motion of what it moves (encoder counts a motor turn, the gear, a wheel or a
screw, the direction), and :class:`ScaledMotion`, mixed into a drive, offers its commands and
readings in metres, radians (positions also in degrees), m/s and rad/s of the output, so a cart never multiplies raw counts.
The CiA 402 driver and the model drive of stepped tests share this one implementation, so a cart
tested on the model converts exactly as it will on the bus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.base import DriverError
from drivers.config import setting


class UnitsError(DriverError, ValueError):
    """A scaled command or reading whose conversion the drive's ``units`` table does not give."""


class UnitsSettingError(ValueError):
    """A bad value in a ``units`` table; ``key`` names the key."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key


@dataclass(frozen=True)
class DriveUnits:
    """How a drive's raw units relate to the motion of what it moves (the ``units`` table).

    The driver's scaled API (``set_velocity_mps``, ``actual_position_rad``, ...) converts with
    these, so a cart deals in metres, radians and seconds and never in counts. Radians are of
    the output (after the gear); metres need a wheel or a screw. Raw counts and motor rpm stay
    available beside them.
    """

    counts_per_revolution: float | None = setting(None, doc="position units (0x6064, 0x607A) per motor turn; positive")
    gear_ratio: float = setting(1.0, doc="motor turns per output turn; positive")
    wheel_radius_m: float | None = setting(None, unit="m", doc="a wheel: metres of travel per radian of output; positive")
    lead_m_per_revolution: float | None = setting(None, unit="m", doc="a screw or belt: metres per output turn; positive; not with `wheel_radius_m`")
    direction: int = setting(1, doc="1, or -1: the output's positive direction is the motor's negative one")

    def validate(self) -> None:
        for key in ("counts_per_revolution", "gear_ratio", "wheel_radius_m", "lead_m_per_revolution"):
            value = getattr(self, key)
            if value is not None and value <= 0:
                raise UnitsSettingError(key, f"must be positive, got {value}")
        if self.wheel_radius_m is not None and self.lead_m_per_revolution is not None:
            raise UnitsSettingError(
                "lead_m_per_revolution", "give wheel_radius_m or lead_m_per_revolution, not both"
            )
        if self.direction not in (1, -1):
            raise UnitsSettingError("direction", f"must be 1 or -1, got {self.direction!r}")

    @property
    def radians_per_motor_revolution(self) -> float:
        """Output radians per motor turn, signed by ``direction``."""
        return self.direction * 2.0 * math.pi / self.gear_ratio

    @property
    def radians_per_count(self) -> float | None:
        """Output radians per position unit, signed; None without ``counts_per_revolution``."""
        if self.counts_per_revolution is None:
            return None
        return self.radians_per_motor_revolution / self.counts_per_revolution

    @property
    def metres_per_radian(self) -> float | None:
        """Metres of travel per output radian; None when the output is a plain shaft."""
        if self.wheel_radius_m is not None:
            return self.wheel_radius_m
        if self.lead_m_per_revolution is not None:
            return self.lead_m_per_revolution / (2.0 * math.pi)
        return None


def finite_number(value: float, who: str, what: str) -> float:
    """``value`` when it is a finite int or float, else a ``ValueError`` naming ``who`` and ``what``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{who}: {what} must be a finite number, got {value!r}")
    return value


class ScaledMotion:
    """The scaled API of a drive, from its :class:`DriveUnits`: ``*_rad``, ``*_m``, ``*_radps``, ``*_mps``.

    Mixed into a drive that has ``set_velocity(rpm)``, ``actual_velocity`` (motor rpm),
    ``set_target_position(counts)`` and ``actual_position`` (counts), and a ``_who`` naming it
    in messages; the drive calls :meth:`_use_units` once in its ``__init__``. Each scaled form
    goes through the raw one, so it keeps that one's mode checks (``WrongModeError``); a form
    the table does not give raises :class:`UnitsError` naming the missing key.
    """

    _who: str

    def _use_units(self, units: DriveUnits) -> None:
        self._units = units
        self._radps_per_rpm = units.radians_per_motor_revolution / 60.0
        self._radians_per_count = units.radians_per_count
        self._metres_per_radian = units.metres_per_radian

    @property
    def units(self) -> DriveUnits:
        """The drive's ``units`` table."""
        return self._units

    def _radians_per_count_needed(self, what: str) -> float:
        if self._radians_per_count is None:
            raise UnitsError(f"{self._who}: {what} needs units.counts_per_revolution in the drive's settings")
        return self._radians_per_count

    def _metres_per_radian_needed(self, what: str) -> float:
        if self._metres_per_radian is None:
            raise UnitsError(
                f"{self._who}: {what} needs units.wheel_radius_m or units.lead_m_per_revolution in the "
                f"drive's settings (without them the output is a shaft: use the _rad / _radps forms)"
            )
        return self._metres_per_radian

    def set_velocity_radps(self, radians_per_second: float) -> None:
        """Set the velocity command as the output's rad/s (``units``: gear ratio, direction)."""
        value = finite_number(radians_per_second, self._who, "velocity command")
        self.set_velocity(value / self._radps_per_rpm)

    def set_velocity_mps(self, metres_per_second: float) -> None:
        """Set the velocity command as the output's m/s (``units``: also wheel radius or lead)."""
        metres = self._metres_per_radian_needed("set_velocity_mps()")
        value = finite_number(metres_per_second, self._who, "velocity command")
        self.set_velocity(value / metres / self._radps_per_rpm)

    @property
    def actual_velocity_radps(self) -> float:
        """``actual_velocity`` as the output's rad/s."""
        return self.actual_velocity * self._radps_per_rpm

    @property
    def actual_velocity_mps(self) -> float:
        """``actual_velocity`` as the output's m/s."""
        metres = self._metres_per_radian_needed("actual_velocity_mps")
        return self.actual_velocity * self._radps_per_rpm * metres

    def set_target_position_rad(self, radians: float) -> None:
        """``set_target_position`` with the output's angle in radians."""
        per_count = self._radians_per_count_needed("set_target_position_rad()")
        value = finite_number(radians, self._who, "target position")
        self.set_target_position(round(value / per_count))

    def set_target_position_deg(self, degrees: float) -> None:
        """``set_target_position`` with the output's angle in degrees."""
        value = finite_number(degrees, self._who, "target position")
        self.set_target_position_rad(math.radians(value))

    def set_target_position_m(self, metres: float) -> None:
        """``set_target_position`` with the output's travel in metres."""
        per_radian = self._metres_per_radian_needed("set_target_position_m()")
        per_count = self._radians_per_count_needed("set_target_position_m()")
        value = finite_number(metres, self._who, "target position")
        self.set_target_position(round(value / per_radian / per_count))

    @property
    def actual_position_rad(self) -> float:
        """``actual_position`` as the output's angle in radians."""
        return self.actual_position * self._radians_per_count_needed("actual_position_rad")

    @property
    def actual_position_deg(self) -> float:
        """``actual_position`` as the output's angle in degrees."""
        return math.degrees(self.actual_position_rad)

    @property
    def actual_position_m(self) -> float:
        """``actual_position`` as the output's travel in metres."""
        per_radian = self._metres_per_radian_needed("actual_position_m")
        per_count = self._radians_per_count_needed("actual_position_m")
        return self.actual_position * per_count * per_radian


__all__ = ["DriveUnits", "ScaledMotion", "UnitsError", "UnitsSettingError", "finite_number"]
