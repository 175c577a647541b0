"""Cart IO fields: values set from above (upper IO), from the hardware (lower IO), or shown only.

They mirror the seed's ``[AsUpperIO]``, ``[AsLowerIO]`` and ``[IOObjectMonitor]``. A field is a
plain attribute for the plugin (reads and writes cost what an attribute costs); the field object
on the class carries what a dashboard or a config needs to know about it.
"""

from __future__ import annotations

import copy
import enum
from dataclasses import dataclass
from typing import Any, Generic, TypeVar, overload

ValueT = TypeVar("ValueT")


class FieldKind(enum.Enum):
    UPPER_IO = "upper_io"  # written from above: operator, navigation, dashboard
    LOWER_IO = "lower_io"  # written by the loops from the hardware
    MONITOR = "monitor"  # shown on the dashboard


@dataclass(frozen=True)
class FieldInfo:
    """What is declared about one field, for listing and for validating outside writes."""

    name: str
    kind: FieldKind
    default: Any
    minimum: float | None
    maximum: float | None
    unit: str
    description: str


class IOField(Generic[ValueT]):
    """A declared cart field. On an instance it reads as its value; on the class as itself."""

    def __init__(
        self,
        kind: FieldKind,
        default: ValueT,
        *,
        minimum: float | None = None,
        maximum: float | None = None,
        unit: str = "",
        description: str = "",
    ) -> None:
        if minimum is not None and maximum is not None and minimum > maximum:
            raise ValueError(f"minimum {minimum!r} is above maximum {maximum!r}")
        self.kind = kind
        self.default = default
        self.minimum = minimum
        self.maximum = maximum
        self.unit = unit
        self.description = description
        self.name = "<unnamed>"

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    @overload
    def __get__(self, instance: None, owner: type) -> IOField[ValueT]: ...

    @overload
    def __get__(self, instance: object, owner: type) -> ValueT: ...

    def __get__(self, instance: object | None, owner: type) -> Any:
        if instance is None:
            return self
        # Non-data descriptor: the first read stores a private copy of the default, after which
        # the instance attribute shadows this descriptor and reads cost a dict lookup.
        value = copy.copy(self.default)
        instance.__dict__[self.name] = value
        return value

    @property
    def info(self) -> FieldInfo:
        return FieldInfo(
            self.name, self.kind, self.default, self.minimum, self.maximum, self.unit,
            self.description,
        )

    def coerce(self, value: Any) -> ValueT:
        """Check a value written from outside the loops (dashboard, command line).

        Returns it converted to the default's type; raises ``ValueError`` naming the field.
        """
        expected = type(self.default)
        try:
            if expected is bool:
                if isinstance(value, str):
                    lowered = value.strip().lower()
                    if lowered not in ("true", "false", "1", "0", "on", "off"):
                        raise ValueError
                    converted: Any = lowered in ("true", "1", "on")
                elif isinstance(value, (bool, int)):
                    converted = bool(value)
                else:
                    raise ValueError
            elif expected in (int, float):
                if isinstance(value, bool):
                    raise ValueError
                converted = expected(value)
                if expected is float and converted != converted:  # NaN
                    raise ValueError
            elif expected is str:
                converted = str(value)
            else:
                raise ValueError
        except (TypeError, ValueError):
            raise ValueError(
                f"field {self.name!r}: expected {expected.__name__}, got {value!r}"
            ) from None
        if self.minimum is not None and converted < self.minimum:
            raise ValueError(f"field {self.name!r}: {converted!r} is below minimum {self.minimum!r}")
        if self.maximum is not None and converted > self.maximum:
            raise ValueError(f"field {self.name!r}: {converted!r} is above maximum {self.maximum!r}")
        return converted

    def __repr__(self) -> str:
        return f"{self.kind.value}({self.default!r}, name={self.name!r})"


def _field_factory(kind: FieldKind):
    def make(
        default: Any = 0.0,
        *,
        minimum: float | None = None,
        maximum: float | None = None,
        unit: str = "",
        description: str = "",
    ) -> Any:
        return IOField(
            kind, default, minimum=minimum, maximum=maximum, unit=unit, description=description
        )

    make.__name__ = kind.value
    make.__doc__ = f"Declare a cart field of kind {kind.value} with its default value."
    return make


upper_io = _field_factory(FieldKind.UPPER_IO)
lower_io = _field_factory(FieldKind.LOWER_IO)
monitor = _field_factory(FieldKind.MONITOR)


def fields_of(cart_class: type) -> list[IOField[Any]]:
    """Every IO field declared on ``cart_class`` and its bases, in declaration order."""
    seen: dict[str, IOField[Any]] = {}
    for klass in reversed(cart_class.__mro__):
        for name, value in vars(klass).items():
            if isinstance(value, IOField):
                seen.pop(name, None)
                seen[name] = value
    return list(seen.values())
