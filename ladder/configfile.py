"""Reading a deployment's TOML file, with errors that name the file."""

from __future__ import annotations

import sys
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10
    import tomli as tomllib

from ladder.errors import LadderError


def read_toml(path: str) -> dict[str, Any]:
    """The TOML file at ``path`` as a dict; :class:`LadderError` naming it when absent or invalid."""
    try:
        with open(path, "rb") as file:
            return tomllib.load(file)
    except FileNotFoundError:
        raise LadderError(f"config {path!r}: no such file") from None
    except IsADirectoryError:
        raise LadderError(f"config {path!r}: is a directory, not a TOML file") from None
    except tomllib.TOMLDecodeError as error:
        raise LadderError(f"config {path!r}: not valid TOML: {error}") from None


def parse_toml(text: str, where: str) -> dict[str, Any]:
    """TOML text as a dict; ``where`` names its source in the error."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise LadderError(f"config {where!r}: not valid TOML: {error}") from None
