"""The ASCII line parser: good lines, checksums, and random bytes (only ProtocolError may come out)."""

from __future__ import annotations

import random

import pytest

from drivers.serial.protocol import (
    ProtocolError,
    checksum,
    encode_line,
    parse_feedback,
    parse_request,
    parse_value,
)


def test_lines_round_trip_with_and_without_checksum() -> None:
    assert encode_line("f 0", with_checksum=True) == b"f 0*%d\n" % checksum(b"f 0")
    for with_checksum in (False, True):
        request = parse_request(encode_line("v 1 -2.5", with_checksum))
        assert (request.verb, request.motor, request.value, request.with_checksum) == ("v", 1, -2.5, with_checksum)
        feedback = parse_feedback(encode_line("12.5 -3.25", with_checksum))
        assert (feedback.position, feedback.velocity) == (12.5, -3.25)
    assert parse_value(b"8\n", "axis0.current_state") == 8


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        (b"", "empty"),
        (b"   \n", "blank"),
        (b"f 0*99\n", "checksum"),
        (b"f 0*x\n", "checksum"),
        (b"12.5\n", "expected '<pos> <vel>'"),
        (b"12.5 nan\n", "not finite"),
        (b"1 2\xff\n", "not ASCII"),
        (b"1\x00 2\n", "control"),
        (b"1" * 200 + b"\n", "longer"),
    ],
)
def test_malformed_feedback_is_a_protocol_error_saying_why(line: bytes, reason: str) -> None:
    with pytest.raises(ProtocolError, match=reason):
        parse_feedback(line)


def test_invalid_property_answer_names_the_property() -> None:
    with pytest.raises(ProtocolError, match="axis0.nonsense"):
        parse_value(b"invalid property\n", "axis0.nonsense")


@pytest.mark.parametrize("parser", [parse_request, parse_feedback, lambda line: parse_value(line, "p")])
def test_random_bytes_raise_only_protocol_error(parser) -> None:
    generator = random.Random(20240605)
    alphabet = b"0123456789 .-+*eEvfrwsc\nxaxis_"
    parsed = 0
    for _ in range(20000):
        if generator.random() < 0.5:
            line = bytes(generator.randrange(256) for _ in range(generator.randrange(0, 40)))
        else:
            line = bytes(generator.choice(alphabet) for _ in range(generator.randrange(0, 40)))
        try:
            parser(line)
            parsed += 1
        except ProtocolError:
            pass
    assert parsed > 0  # the generator also produced some valid lines
