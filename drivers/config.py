"""Typed driver settings read from plain mappings (a TOML table, a dict in a test).

Each driver declares its settings as a frozen dataclass; :func:`settings_from_mapping` builds
one from a mapping, refusing unknown keys, missing required keys and values of the wrong type,
with an error that names where the mapping came from, the key and the value.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from drivers.base import DriverError

SettingsT = TypeVar("SettingsT")


class ConfigError(DriverError, ValueError):
    """A driver setting is missing, unknown or has a bad value."""

    def __init__(self, where: str, key: str | None, message: str) -> None:
        self.where = where
        self.key = key
        location = f"{where}: {key}" if key else where
        super().__init__(f"{location}: {message}")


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


def _describe(annotation: Any) -> str:
    if isinstance(annotation, type):
        return annotation.__name__
    return str(annotation).replace("typing.", "")


def settings_from_mapping(
    settings_type: type[SettingsT], mapping: Mapping[str, Any] | None, where: str
) -> SettingsT:
    """Build ``settings_type`` (a dataclass) from ``mapping``; ``where`` names its source.

    Nested dataclass fields are read from nested mappings, with ``where`` extended by the key.
    A dataclass may define ``validate(self) -> None`` raising ``ValueError`` for range checks;
    the message is wrapped into a :class:`ConfigError` naming ``where``.
    """
    if not dataclasses.is_dataclass(settings_type):
        raise TypeError(f"{settings_type!r} is not a dataclass")
    mapping = {} if mapping is None else mapping
    if not isinstance(mapping, Mapping):
        raise ConfigError(where, None, f"expected a table of settings, got {mapping!r}")
    hints = typing.get_type_hints(settings_type)
    fields = {field.name: field for field in dataclasses.fields(settings_type) if field.init}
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
        if not _accepts(annotation, value):
            raise ConfigError(
                where, name, f"expected {_describe(annotation)}, got {value!r}"
            )
        if annotation is float and isinstance(value, int):
            value = float(value)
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
