"""Reading a cart's deployment config: one TOML file, one table per device or concern.

A cart declares its whole config as a frozen dataclass whose fields are the file's top-level
tables (each itself a settings dataclass, most of them the drivers' own). :func:`read_cart_config`
checks a mapping against it with :func:`drivers.config.settings_from_mapping`, so an unknown
table or key, a missing required key or a value of the wrong type is a
:class:`~drivers.config.ConfigError` naming the file, the table path, the key and the value.

Three top-level tables belong to the ``ladder`` command rather than to the cart and are taken out
before the cart sees its config: ``[loops]`` (interval overrides, see :mod:`ladder.plugins`),
``[fields]`` (upper IO fields' ``stale_after_ms``, the same) and ``[bench]`` (the simulated peers
a bench run starts, see :mod:`bench`).
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from drivers.config import ConfigError, settings_from_mapping

ConfigT = TypeVar("ConfigT")

#: Tables of a config file that the ``ladder`` command consumes itself.
COMMAND_TABLES = ("loops", "fields", "bench")


def _dataclass_in(annotation: Any) -> type | None:
    """The dataclass a table is read into: ``Settings`` or ``Settings | None``."""
    if dataclasses.is_dataclass(annotation):
        return annotation  # type: ignore[return-value]
    for arm in typing.get_args(annotation):
        if dataclasses.is_dataclass(arm):
            return arm  # type: ignore[return-value]
    return None


def read_cart_config(config_type: type[ConfigT], mapping: Mapping[str, Any] | None, source: str) -> ConfigT:
    """Build ``config_type`` from ``mapping``; ``source`` (a file name) starts every error.

    The command's own tables (``[loops]``, ``[fields]``, ``[bench]``) are ignored here.
    """
    mapping = dict(mapping or {})
    for table in COMMAND_TABLES:
        mapping.pop(table, None)
    hints = typing.get_type_hints(config_type)
    fields = {field.name: field for field in dataclasses.fields(config_type)}  # type: ignore[arg-type]
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        known = ", ".join(sorted([*fields, *COMMAND_TABLES]))
        raise ConfigError(source, unknown[0], f"unknown table (known: {known})")
    values: dict[str, Any] = {}
    for name, field in fields.items():
        annotation = hints[name]
        if name not in mapping:
            if field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
                raise ConfigError(source, name, f"required table [{name}] is missing")
            continue
        table_type = _dataclass_in(annotation)
        if table_type is not None:
            values[name] = settings_from_mapping(table_type, mapping[name], f"{source}: {name}")
        else:
            values[name] = mapping[name]
    return config_type(**values)

