"""Cart IO fields: values set from above (upper IO), from the hardware (lower IO), or shown only.

They mirror the seed's ``[AsUpperIO]``, ``[AsLowerIO]`` and ``[IOObjectMonitor]``. A field is a
plain attribute for the plugin (reads and writes cost what an attribute costs); the field object
on the class carries what a dashboard or a config needs to know about it.
"""

from __future__ import annotations

import copy
import enum
import math
import reprlib
from dataclasses import dataclass
from typing import Any, Generic, TypeVar, overload

from ladder.errors import FieldValueError

ValueT = TypeVar("ValueT")

_SHORT = reprlib.Repr()
_SHORT.maxstring = 60
_SHORT.maxother = 60
_SHORT.maxlong = 40


def short_repr(value: Any) -> str:
    """``repr(value)`` cut to a readable length, for messages about values given from outside."""
    try:
        return _SHORT.repr(value)
    except ValueError:  # an int with more digits than Python will print
        return f"an int of {value.bit_length()} bits"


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
    #: Upper IO only: past this many ms without a write from outside, the field reads its default
    #: (see ``HostCore.write_field``); None: a value stands until the next write.
    stale_after_ms: float | None = None


def check_stale_after_ms(value: Any) -> float:
    """``value`` as a ``stale_after_ms``: a positive finite number of ms; ValueError saying what
    is wrong otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
        math.isfinite(value) and value > 0
    ):
        raise ValueError(f"expected a positive finite number of ms, got {short_repr(value)}")
    return float(value)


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
        stale_after_ms: float | None = None,
    ) -> None:
        if stale_after_ms is not None:
            if kind is not FieldKind.UPPER_IO:
                raise ValueError(f"stale_after_ms applies to only upper_io fields (written from outside), "
                                 f"not {kind.value}")
            try:
                stale_after_ms = check_stale_after_ms(stale_after_ms)
            except ValueError as error:
                raise ValueError(f"stale_after_ms: {error}") from None
        for limit_name, limit in (("minimum", minimum), ("maximum", maximum)):
            if limit is None:
                continue
            if type(default) not in (int, float):
                raise ValueError(f"{limit_name} {limit!r}: limits apply to only int and float fields, "
                                 f"and the default {default!r} is a {type(default).__name__}")
            if not isinstance(limit, (int, float)) or isinstance(limit, bool) or (
                isinstance(limit, float) and not math.isfinite(limit)
            ):
                raise ValueError(f"{limit_name} must be a finite number or None, got {limit!r}")
        if minimum is not None and maximum is not None and minimum > maximum:
            raise ValueError(f"minimum {minimum!r} is above maximum {maximum!r}")
        self.kind = kind
        self.default = default
        self.minimum = minimum
        self.maximum = maximum
        self.unit = unit
        self.description = description
        self.stale_after_ms = stale_after_ms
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
            self.description, self.stale_after_ms,
        )

    def with_stale_after_ms(self, stale_after_ms: float) -> IOField[ValueT]:
        """A copy of this upper IO field that goes stale after ``stale_after_ms`` (a deployment's
        setting); ValueError for a field that is not upper IO or a value that is no positive number."""
        changed = IOField(
            self.kind, self.default, minimum=self.minimum, maximum=self.maximum, unit=self.unit,
            description=self.description, stale_after_ms=stale_after_ms,
        )
        changed.name = self.name
        return changed

    def coerce(self, value: Any, *, parse_text: bool = True) -> ValueT:
        """Check a value written from outside the loops (dashboard, command line, bench script).

        Returns it as the field's type (the default's: bool, int, float or str), within
        ``minimum`` .. ``maximum``; raises :class:`FieldValueError` naming the field, the value and
        the rule. Nothing is converted by guessing:

        - bool: ``True`` or ``False`` only (not 0, 1 or 2);
        - int: an int, or a float with a whole value (1.0 is 1; 1.9 is refused); never a bool;
        - float: an int or a float, finite (NaN and infinities are refused); never a bool;
        - str: a str only.

        With ``parse_text`` (the default, for text sources such as a form field or a command
        line) a string is read as the field's type first: ``"1.5"`` for a float, ``"3"`` or
        ``"3.0"`` for an int, ``"true"`` or ``"false"`` (any case) for a bool. A typed source such
        as a TOML file passes ``parse_text=False``: there a string is only a str field's value.
        """
        expected = type(self.default)
        given = value
        if parse_text and isinstance(value, str) and expected in (bool, int, float):
            value = self._parse_text(value, expected)
        if expected is bool:
            if not isinstance(value, bool):
                raise self._refuse(given, "expected bool")
            converted: Any = value
        elif expected is int:
            if isinstance(value, float) and math.isfinite(value) and value.is_integer():
                value = int(value)
            if not isinstance(value, int) or isinstance(value, bool):
                raise self._refuse(given, "expected int")
            converted = value
        elif expected is float:
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise self._refuse(given, "expected float")
            try:
                converted = float(value)
            except OverflowError:  # an int beyond the largest float
                converted = math.inf
            if not math.isfinite(converted):
                raise self._refuse(given, "expected a finite float")
        elif expected is str:
            if not isinstance(value, str):
                raise self._refuse(given, "expected str")
            converted = value
        else:
            raise self._refuse(given, f"a {expected.__name__} field cannot be written from outside")
        if self.minimum is not None and converted < self.minimum:
            raise FieldValueError(self.name, given, f"{short_repr(converted)} is below minimum {self.minimum!r}")
        if self.maximum is not None and converted > self.maximum:
            raise FieldValueError(self.name, given, f"{short_repr(converted)} is above maximum {self.maximum!r}")
        return converted

    @staticmethod
    def _parse_text(text: str, expected: type) -> Any:
        """``text`` read as a bool, int or float; unchanged when it is none (the caller refuses)."""
        stripped = text.strip()
        if expected is bool:
            return {"true": True, "false": False}.get(stripped.lower(), text)
        try:
            return int(stripped) if expected is int else float(stripped)
        except ValueError:
            pass
        if expected is int:
            try:
                return float(stripped)  # "3.0" and "1e3" are whole numbers written as floats
            except ValueError:
                pass
        return text

    def _refuse(self, value: Any, rule: str) -> FieldValueError:
        return FieldValueError(self.name, value, f"{rule}, got {short_repr(value)}")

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


def upper_io(
    default: Any = 0.0,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    unit: str = "",
    description: str = "",
    stale_after_ms: float | None = None,
) -> Any:
    """Declare a cart field of kind upper_io (written from outside the loops) with its default value.

    ``stale_after_ms``: a command that must keep coming (a remote's velocity at 10 Hz). Once
    that many ms pass with no write through the host, the host sets the field to its default
    and tells the cart (a warning toast, ``CartDefinition.on_stale``); the next write lifts it.
    """
    return IOField(
        FieldKind.UPPER_IO, default, minimum=minimum, maximum=maximum, unit=unit,
        description=description, stale_after_ms=stale_after_ms,
    )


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
