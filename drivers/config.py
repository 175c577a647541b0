"""Typed driver settings read from plain mappings (a TOML table, a dict in a test).

Each driver declares its settings as a frozen dataclass; :func:`settings_from_mapping` builds
one from a mapping, refusing unknown keys, missing required keys and values of the wrong type,
with an error that names where the mapping came from, the key and the value.

It is also the one place where numbers are checked, for every settings dataclass alike: every
float anywhere in a setting (inside lists and free-form tables too) must be finite and at most
:data:`FLOAT_MAGNITUDE_LIMIT` in magnitude, every int within TOML's 64-bit range
(:data:`INT_RANGE`), and a dataclass may declare tighter ranges for its fields in a class
attribute ``RANGES`` (field name -> :class:`Range`), checked here before its ``validate()``.
A field whose values another part checks by its own rules says so in its metadata
(:data:`VALUES_CHECKED_BY_USER`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import reprlib
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, Literal, TypeVar

from drivers.base import DriverError

SettingsT = TypeVar("SettingsT")

#: No float setting is larger in magnitude: beyond it a time, a speed or a scale is a typo, and
#: a wait that long overflows the platform's timers.
FLOAT_MAGNITUDE_LIMIT = 1e9
#: TOML integers are 64-bit signed; a parser may hand over larger ones, which are refused.
INT_RANGE = (-(2**63), 2**63 - 1)
#: Field metadata key: this setting holds values that whoever uses them checks with rules of its
#: own (a bench script's field values, by the cart's fields), so no number check applies here.
VALUES_CHECKED_BY_USER = "values_checked_by_user"
#: How many path parts an error shows of a value nested deep in a setting.
_PATH_PARTS_SHOWN = 8

_SHORT = reprlib.Repr()
_SHORT.maxstring = 60
_SHORT.maxother = 60
_SHORT.maxlong = 40


def _shown(value: Any) -> str:
    try:
        return _SHORT.repr(value)
    except ValueError:  # an int with more digits than Python will print
        return f"an int of {value.bit_length()} bits"


@dataclasses.dataclass(frozen=True)
class Range:
    """The values a numeric setting may take: ``minimum`` .. ``maximum`` (either may be None).

    ``minimum_exclusive`` leaves the minimum itself out (``Range(0, 60, minimum_exclusive=True)``
    is a positive number of at most 60). Declared in a settings dataclass's ``RANGES``.
    """

    minimum: float | None = None
    maximum: float | None = None
    minimum_exclusive: bool = False

    def contains(self, value: float) -> bool:
        if self.minimum is not None:
            if value < self.minimum or (self.minimum_exclusive and value == self.minimum):
                return False
        return self.maximum is None or value <= self.maximum

    def describe(self) -> str:
        """The rule as a message says it: "0 .. 1", "above 0 and at most 60", "at least 0"."""
        low, high = _plain(self.minimum), _plain(self.maximum)
        if self.minimum is not None and self.maximum is not None and not self.minimum_exclusive:
            return f"{low} .. {high}"
        parts = []
        if self.minimum is not None:
            parts.append(f"{'above' if self.minimum_exclusive else 'at least'} {low}")
        if self.maximum is not None:
            parts.append(f"at most {high}")
        return " and ".join(parts) or "any number"


def _plain(number: float | None) -> str:
    """A limit as a person writes it: 3600000 rather than 3.6e+06, 0.5 rather than 0.50."""
    if number is None:
        return ""
    if float(number).is_integer() and abs(number) < 1e15:
        return str(int(number))
    return f"{number:g}"


class ConfigError(DriverError, ValueError):
    """A driver setting is missing, unknown or has a bad value."""

    def __init__(self, where: str, key: str | None, message: str) -> None:
        self.where = where
        self.key = key
        location = f"{where}: {key_text(key)}" if key else where
        super().__init__(f"{location}: {message}")


def key_text(key: Any) -> str:
    """A key as an error shows it: as written when plain, quoted when it holds a newline, a
    control character or edge spaces (so that an error stays one readable line)."""
    if isinstance(key, str) and key and key.isprintable() and key == key.strip():
        return key
    return _shown(key)


def _accepts(annotation: Any, value: Any) -> bool:
    origin = typing.get_origin(annotation)
    if annotation is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_accepts(arm, value) for arm in typing.get_args(annotation))
    if annotation is type(None):
        return value is None
    if origin is typing.Literal:
        return value in typing.get_args(annotation)
    if annotation is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin in (tuple, list):
        arms = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            return False
        if origin is tuple and arms and arms[-1] is not Ellipsis:
            return len(arms) == len(value) and all(map(_accepts, arms, value))
        return all(_accepts(arms[0], item) for item in value) if arms else True
    if origin in (dict, Mapping) or annotation in (dict, Mapping):
        return isinstance(value, Mapping)
    if isinstance(annotation, type):
        return isinstance(value, annotation)
    return True


def _optional_dataclass(annotation: Any) -> type | None:
    """The dataclass of a ``Settings | None`` annotation, else None."""
    if typing.get_origin(annotation) not in (typing.Union, types.UnionType):
        return None
    arms = [arm for arm in typing.get_args(annotation) if arm is not type(None)]
    if len(arms) == 1 and isinstance(arms[0], type) and dataclasses.is_dataclass(arms[0]):
        return arms[0]
    return None


def _is_float_setting(annotation: Any) -> bool:
    """``float`` or ``float | None``: a setting whose whole numbers are read as floats."""
    union = typing.get_origin(annotation) in (typing.Union, types.UnionType)
    arms = typing.get_args(annotation) if union else (annotation,)
    return float in arms and int not in arms


def _describe(annotation: Any) -> str:
    if isinstance(annotation, type):
        return annotation.__name__
    return str(annotation).replace("typing.", "")


def _magnitude_problem(value: float) -> str:
    return f"must be a number from {-FLOAT_MAGNITUDE_LIMIT:g} to {FLOAT_MAGNITUDE_LIMIT:g}, got {_shown(value)}"


def _number_problem(value: Any) -> str | None:
    """Why a number found in a setting is refused, or None."""
    if isinstance(value, float):
        if not math.isfinite(value):
            return f"must be a finite number, got {_shown(value)}"
        if abs(value) > FLOAT_MAGNITUDE_LIMIT:
            return _magnitude_problem(value)
    elif isinstance(value, int) and not isinstance(value, bool):
        if not INT_RANGE[0] <= value <= INT_RANGE[1]:
            return (f"must be a whole number from {INT_RANGE[0]} to {INT_RANGE[1]} (TOML's 64-bit "
                    f"integers), got {_shown(value)}")
    return None


def _check_numbers(value: Any, key: str, where: str) -> None:
    """Refuse a bad number anywhere in ``value`` (lists and tables are walked without recursion)."""
    # Each path is a chain (segment, parent): a deep value costs no copying of long paths.
    pending: list[tuple[Any, tuple[str, Any]]] = [(value, (key, None))]
    while pending:
        item, path = pending.pop()
        problem = _number_problem(item)
        if problem is not None:
            segments = []
            while path is not None:
                segment, path = path
                segments.append(segment)
            segments.reverse()
            if len(segments) > _PATH_PARTS_SHOWN:
                segments = [*segments[:_PATH_PARTS_SHOWN], "..."]
            raise ConfigError(where, "".join(segments), problem)
        if isinstance(item, Mapping):
            pending.extend((inner, (f".{name}", path)) for name, inner in reversed(list(item.items())))
        elif isinstance(item, (list, tuple)):
            pending.extend((inner, (f"[{index}]", path)) for index, inner in reversed(list(enumerate(item))))


def _ranges_of(settings_type: type, fields: Mapping[str, Any]) -> Mapping[str, Range]:
    ranges: Mapping[str, Range] = getattr(settings_type, "RANGES", None) or {}
    for name in ranges:
        if name not in fields:
            raise TypeError(f"{settings_type.__name__}.RANGES names {name!r}, which is not one of its fields")
    return ranges


def settings_from_mapping(
    settings_type: type[SettingsT], mapping: Mapping[str, Any] | None, where: str
) -> SettingsT:
    """Build ``settings_type`` (a dataclass) from ``mapping``; ``where`` names its source.

    Nested dataclass fields are read from nested mappings, with ``where`` extended by the key.
    Every number is checked finite and of sane magnitude, and against the dataclass's
    ``RANGES`` (see the module's docstring). A dataclass may also define ``validate(self) ->
    None`` raising ``ValueError`` for checks that relate fields; the message is wrapped into a
    :class:`ConfigError` naming ``where``.
    """
    if not dataclasses.is_dataclass(settings_type):
        raise TypeError(f"{settings_type!r} is not a dataclass")
    mapping = {} if mapping is None else mapping
    if not isinstance(mapping, Mapping):
        raise ConfigError(where, None, f"expected a table of settings, got {_shown(mapping)}")
    hints = typing.get_type_hints(settings_type)
    fields = {field.name: field for field in dataclasses.fields(settings_type) if field.init}
    ranges = _ranges_of(settings_type, fields)
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise ConfigError(
            where, unknown[0], f"unknown setting (known: {', '.join(sorted(fields))})"
        )
    values: dict[str, Any] = {}
    for name, field in fields.items():
        annotation = hints[name]
        if name not in mapping:
            if field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
                raise ConfigError(where, name, "required setting is missing")
            continue
        value = mapping[name]
        if isinstance(annotation, type) and dataclasses.is_dataclass(annotation):
            values[name] = settings_from_mapping(annotation, value, f"{where}.{name}")
            continue
        optional = _optional_dataclass(annotation)
        if optional is not None and isinstance(value, Mapping):
            # ``Settings | None``: a table gives the settings; absent, the default (often None).
            values[name] = settings_from_mapping(optional, value, f"{where}.{name}")
            continue
        if not _accepts(annotation, value):
            raise ConfigError(
                where, name, f"expected {_describe(annotation)}, got {_shown(value)}"
            )
        if isinstance(value, int) and not isinstance(value, bool) and _is_float_setting(annotation):
            # A float written as a whole number (also for ``float | None``).
            if abs(value) > FLOAT_MAGNITUDE_LIMIT:  # checked first: float() of a huge int overflows
                raise ConfigError(where, name, _magnitude_problem(value))
            value = float(value)
        if not field.metadata.get(VALUES_CHECKED_BY_USER):
            _check_numbers(value, name, where)
        allowed = ranges.get(name)
        if allowed is not None and isinstance(value, (int, float)) and not isinstance(value, bool) \
                and not allowed.contains(value):
            raise ConfigError(where, name, f"must be {allowed.describe()}, got {_shown(value)}")
        if isinstance(value, list) and typing.get_origin(annotation) is tuple:
            value = tuple(value)
        values[name] = value
    settings = settings_type(**values)
    validate = getattr(settings, "validate", None)
    if validate is not None:
        try:
            validate()
        except ValueError as error:
            raise ConfigError(where, getattr(error, "key", None), str(error)) from None
    return settings


# --- the documentation of settings ----------------------------------------------------------------

#: Field metadata keys: what a setting means, and its unit. The plugin guide's key tables are
#: generated from them, the fields' types and defaults and the ``RANGES`` (:func:`settings_key_rows`).
DOC = "doc"
UNIT = "unit"


def setting(default: Any = dataclasses.MISSING, *, doc: str, unit: str = "",
            factory: Any = None, **metadata: Any) -> Any:
    """A settings field with its meaning and unit kept for the generated documentation."""
    metadata = {DOC: doc, UNIT: unit, **metadata}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def _toml_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{key} = {_toml_text(item)}" for key, item in value.items()) + " }" if value else "{}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_text(item) for item in value) + "]"
    return repr(value)


def _type_text(annotation: Any) -> str:
    origin = typing.get_origin(annotation)
    arguments = typing.get_args(annotation)
    if origin is Literal:
        return " or ".join(f"`{_toml_text(value)}`" for value in arguments)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_text(arm) for arm in arguments if arm is not type(None))
    if origin in (list, tuple):
        if origin is tuple and arguments and arguments[-1] is not Ellipsis:
            return f"array of {len(arguments)} {_type_text(arguments[0])}s"
        return f"array of {_type_text(arguments[0])}s" if arguments else "array"
    if origin in (dict, Mapping) or annotation in (dict, Mapping):
        return "table"
    if isinstance(annotation, type) and dataclasses.is_dataclass(annotation):
        return "table"
    return {float: "number", int: "integer", str: "string", bool: "boolean"}.get(annotation, str(annotation))


def _given_keys(value: Any) -> dict[str, Any]:
    """The keys a table must give to make the settings dataclass ``value``: those that are
    required or differ from their defaults."""
    given = {}
    for entry in dataclasses.fields(value):
        item = getattr(value, entry.name)
        if entry.default_factory is not dataclasses.MISSING:
            default = entry.default_factory()
        else:
            default = entry.default
        if default is dataclasses.MISSING or item != default:
            given[entry.name] = _given_keys(item) if dataclasses.is_dataclass(item) else item
    return given


def _default_text(entry: dataclasses.Field[Any]) -> str:
    if entry.default_factory is not dataclasses.MISSING:
        value = entry.default_factory()
        if dataclasses.is_dataclass(value):
            given = _given_keys(value)
            return f"(rows below; here `{_toml_text(given)}`)" if given else "(rows below)"
        return f"`{_toml_text(value)}`"
    if entry.default is dataclasses.MISSING:
        return "required"
    if entry.default is None:
        return "absent"
    if dataclasses.is_dataclass(entry.default):
        return f"`{_toml_text(_given_keys(entry.default))}`"
    return f"`{_toml_text(entry.default)}`"


def settings_key_rows(where: str, settings_type: type) -> list[str]:
    """One Markdown table row per key of ``settings_type``: ``| where | key | type | default |
    allowed | unit | meaning |``, from its fields (``DOC`` and ``UNIT`` metadata) and ``RANGES``."""
    hints = typing.get_type_hints(settings_type)
    ranges: Mapping[str, Range] = getattr(settings_type, "RANGES", {})
    rows = []
    for entry in dataclasses.fields(settings_type):
        allowed = ranges[entry.name].describe() if entry.name in ranges else ""
        rows.append(
            f"| {where} | `{entry.name}` | {_type_text(hints[entry.name])} | {_default_text(entry)} "
            f"| {allowed} | {entry.metadata.get(UNIT, '')} | {entry.metadata[DOC]} |"
        )
    return rows


#: The header of a table of :func:`settings_key_rows`.
KEY_TABLE_HEADER = ("| table | key | type | default | allowed | unit | meaning |", "|---|---|---|---|---|---|---|")


def settings_keys_markdown(tables: Sequence[tuple[str, type]]) -> str:
    """A Markdown table of the keys of each ``(where, settings_type)``, in order."""
    lines = list(KEY_TABLE_HEADER)
    for where, settings_type in tables:
        lines += settings_key_rows(where, settings_type)
    return "\n".join(lines) + "\n"
