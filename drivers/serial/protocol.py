"""A line-based ASCII motor-controller protocol in the style of ODrive's ASCII protocol.

The subset implemented (host → device; each line ends with ``\\n``; ``<motor>`` is 0 or 1)::

    v <motor> <velocity>          velocity command in turns/s; no reply
    f <motor>                     feedback request; reply "<position> <velocity>" (turns, turns/s)
    r <property>                  parameter read; reply "<value>" or "invalid property"
    w <property> <value>          parameter write; no reply ("invalid property" when unknown)
    sc                            clear errors; no reply

Properties used by the driver: ``axis<m>.requested_state`` (write 1 idle, 8 closed loop),
``axis<m>.current_state`` (read), ``axis<m>.error`` (read; 0 = none).

Optional checksum, as in ODrive: a line may end in ``*<n>`` where ``n`` is the XOR of every byte
before the ``*``, in decimal. A request sent with a checksum gets its reply with one; a line whose
checksum does not match is rejected. Anything malformed (not ASCII, an unknown verb, a wrong
number of fields, a number that does not parse, a line too long) is a :class:`ProtocolError`;
the parser raises nothing else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.base import DriverError

MAX_LINE = 120
AXIS_IDLE = 1
AXIS_CLOSED_LOOP = 8
INVALID_PROPERTY = "invalid property"


class ProtocolError(DriverError):
    """A line that does not follow the protocol: garbage, partial, bad checksum, bad numbers."""


def checksum(payload: bytes) -> int:
    """XOR of every byte of ``payload``."""
    value = 0
    for byte in payload:
        value ^= byte
    return value


def encode_line(text: str, with_checksum: bool = False) -> bytes:
    """The bytes to send for ``text`` (a line without its ending)."""
    payload = text.encode("ascii")
    if with_checksum:
        payload += b"*%d" % checksum(payload)
    return payload + b"\n"


def decode_line(line: bytes) -> tuple[str, bool]:
    """Text of one received line (ending stripped) and whether it carried a valid checksum."""
    if len(line) > MAX_LINE:
        raise ProtocolError(f"line of {len(line)} bytes is longer than {MAX_LINE}")
    line = line.rstrip(b"\r\n")
    if not line:
        raise ProtocolError("empty line")
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError(f"line is not ASCII: {line[:40]!r}") from None
    if not text.isprintable():
        raise ProtocolError(f"line holds control characters: {line[:40]!r}")
    if "*" not in text:
        return _non_blank(text), False
    payload, _, given = text.rpartition("*")
    if not given.isdigit() or len(given) > 3:
        raise ProtocolError(f"bad checksum field {given!r} in {text[:40]!r}")
    expected = checksum(payload.encode("ascii"))
    if int(given) != expected:
        raise ProtocolError(f"checksum {given} does not match {expected} in {text[:40]!r}")
    return _non_blank(payload), True


def _non_blank(text: str) -> str:
    text = text.strip()
    if not text:
        raise ProtocolError("blank line")
    return text


def parse_number(field: str, what: str) -> float:
    """A finite float from a field; ProtocolError naming ``what`` otherwise."""
    try:
        value = float(field)
    except ValueError:
        raise ProtocolError(f"{what}: {field!r} is not a number") from None
    if not math.isfinite(value):
        raise ProtocolError(f"{what}: {field!r} is not finite")
    return value


@dataclass(frozen=True)
class Feedback:
    """A reply to ``f``: position in turns and velocity in turns/s."""

    position: float
    velocity: float


def parse_feedback(line: bytes) -> Feedback:
    """Parse a reply to ``f <motor>``."""
    text, _ = decode_line(line)
    fields = text.split()
    if len(fields) != 2:
        raise ProtocolError(f"feedback: expected '<pos> <vel>', got {text[:40]!r}")
    return Feedback(parse_number(fields[0], "position"), parse_number(fields[1], "velocity"))


def parse_value(line: bytes, prop: str) -> float:
    """Parse a reply to ``r <prop>``."""
    text, _ = decode_line(line)
    if text == INVALID_PROPERTY:
        raise ProtocolError(f"device does not know property {prop!r}")
    fields = text.split()
    if len(fields) != 1:
        raise ProtocolError(f"{prop}: expected one value, got {text[:40]!r}")
    return parse_number(fields[0], prop)


@dataclass(frozen=True)
class Request:
    """A parsed host → device line (used by the simulator)."""

    verb: str
    motor: int | None = None
    prop: str | None = None
    value: float | None = None
    with_checksum: bool = False


def parse_request(line: bytes) -> Request:
    """Parse a host → device line."""
    text, with_checksum = decode_line(line)
    fields = text.split()
    verb, arguments = fields[0], fields[1:]

    def motor(field: str) -> int:
        if field not in ("0", "1"):
            raise ProtocolError(f"{verb}: motor must be 0 or 1, got {field!r}")
        return int(field)

    if verb == "v" and len(arguments) in (2, 3):
        return Request("v", motor(arguments[0]), value=parse_number(arguments[1], "velocity"),
                       with_checksum=with_checksum)
    if verb == "f" and len(arguments) == 1:
        return Request("f", motor(arguments[0]), with_checksum=with_checksum)
    if verb == "r" and len(arguments) == 1:
        return Request("r", prop=arguments[0], with_checksum=with_checksum)
    if verb == "w" and len(arguments) == 2:
        return Request("w", prop=arguments[0], value=parse_number(arguments[1], arguments[0]),
                       with_checksum=with_checksum)
    if verb == "sc" and not arguments:
        return Request("sc", with_checksum=with_checksum)
    raise ProtocolError(f"unknown or malformed command {text[:40]!r}")
