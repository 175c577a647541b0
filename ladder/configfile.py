"""Reading a deployment's TOML file, with errors that name the file.

Every reason a file cannot be read is a :class:`LadderError` of one line, ``FILE: reason``: the
``ladder`` command prints it as ``ladder: FILE: reason`` and exits 2.
"""

from __future__ import annotations

import codecs
import errno
import tomllib
from typing import Any

from ladder.errors import LadderError
from ladder.fields import short_repr

#: Byte-order marks that say a file is not plain UTF-8, and what it is instead.
_BYTE_ORDER_MARKS = (
    (codecs.BOM_UTF32_LE, "UTF-32"),
    (codecs.BOM_UTF32_BE, "UTF-32"),
    (codecs.BOM_UTF16_LE, "UTF-16"),
    (codecs.BOM_UTF16_BE, "UTF-16"),
)


def key_text(key: object) -> str:
    """A key from a config file as an error shows it: as written when plain, quoted when it holds
    a newline, a control character or edge spaces (so that an error stays one readable line)."""
    if isinstance(key, str) and key and key.isprintable() and key == key.strip():
        return key
    return short_repr(key)


def read_toml(path: str) -> dict[str, Any]:
    """The TOML file at ``path`` as a dict; a one-line :class:`LadderError` naming it when it
    cannot be read: absent, a directory, not permitted, not UTF-8, not TOML, nested too deeply."""
    try:
        with open(path, "rb") as file:
            data = file.read()
    except FileNotFoundError:
        raise LadderError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise LadderError(f"{path}: is a directory, not a TOML file") from None
    except PermissionError:
        raise LadderError(f"{path}: permission denied (cannot read it)") from None
    except OSError as error:
        reason = error.strerror or errno.errorcode.get(error.errno or 0, "") or str(error)
        raise LadderError(f"{path}: cannot read it: {reason}") from None
    except ValueError as error:  # a path with a NUL byte
        raise LadderError(f"{path!r}: not a usable file name: {error}") from None
    return parse_toml_bytes(data, path)


def parse_toml_bytes(data: bytes, where: str) -> dict[str, Any]:
    """TOML file contents as a dict; ``where`` (the file name) starts the one-line error."""
    for mark, encoding in _BYTE_ORDER_MARKS:
        if data.startswith(mark):
            raise LadderError(f"{where}: is {encoding} text (it starts with a {encoding} byte-order mark); "
                              "TOML files must be UTF-8")
    if data.startswith(codecs.BOM_UTF8):
        raise LadderError(f"{where}: starts with a UTF-8 byte-order mark, which TOML does not allow; "
                          "save it as UTF-8 without one")
    if b"\x00" in data:
        line = data.count(b"\n", 0, data.index(b"\x00")) + 1
        raise LadderError(f"{where}: not valid TOML: a NUL byte on line {line} (UTF-16 text without "
                          "a byte-order mark?); TOML files must be UTF-8")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        line = data.count(b"\n", 0, error.start) + 1
        raise LadderError(f"{where}: not UTF-8 text (byte 0x{data[error.start]:02x} on line {line}); "
                          "TOML files must be UTF-8") from None
    return parse_toml(text, where)


def parse_toml(text: str, where: str) -> dict[str, Any]:
    """TOML text as a dict; ``where`` names its source in the one-line error."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise LadderError(f"{where}: not valid TOML: {error}") from None
    except RecursionError:
        # tomllib parses nested arrays and inline tables recursively.
        raise LadderError(f"{where}: not readable: arrays or inline tables nested too deeply") from None
