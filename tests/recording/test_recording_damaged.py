"""``ladder plot`` on a damaged recording: a picture of what could be read with a note of what could
not (exit 0), or one line naming the file and the problem (exit 2); never a traceback or a hang.

Seen before: 10 of 20 one-byte flips of a good recording crashed it (ZstdError), as did a chunk
claiming 2^40 or 2^63 bytes (MemoryError, OverflowError), bad lz4, a fields message that is a list
(AttributeError) and a directory named ``x.mcap``; a FIFO hung it.
"""

from __future__ import annotations

import os
import random
import struct
from pathlib import Path

import pytest

from ladder.cli import main
from ladder.recording import read_recording
from ladder.recording.files import PartFiles, Rotation
from ladder.recording.mcapfile import McapStream

CHUNK = 0x06
MAGIC = 8  # the MCAP magic before the first record


def write_recording(path: Path, fields_message: object = None, compression: str = "zstd") -> Path:
    """A small recording of 40 closed chunks: fields, a loop's ticks, events."""
    from mcap.writer import CompressionType

    stream = McapStream(PartFiles(path, Rotation(max_bytes=None)), "run-1", flush_s=0.0)
    stream.declare("/ladder/fields", "ladder.Fields", {"type": "object"})
    stream.declare("/ladder/loops/Control", "ladder.Tick", {"type": "object"})
    stream.declare("/ladder/events", "ladder.Event", {"type": "object"})
    if compression == "lz4":
        stream.compression = CompressionType.LZ4  # type: ignore[attr-defined]
    stream.set_metadata("ladder.run", {"cart": "Damaged", "fields": "[]", "loops": '[{"name": "Control", "interval_ms": 20}]'})
    stream.open()
    for number in range(40):
        at = 1_000_000_000 + number * 20_000_000
        stream.write("/ladder/fields", at, fields_message if fields_message is not None and number == 20
                     else {"speed": number / 40})
        stream.write("/ladder/loops/Control", at, {"tick": number + 1, "iteration": number, "lateness_ms": 0.1,
                                                   "duration_ms": 0.05, "overrun": False, "failed": False})
        stream.write("/ladder/events", at, {"kind": "set", "text": f"event {number}", "step": None, "detail": {}})
        stream.maintain()  # flush_s=0: every batch closes its chunk
    stream.close()
    return path


def chunk_offsets(data: bytes) -> list[int]:
    """Where each chunk record's content starts."""
    offsets, position = [], MAGIC
    while position + 9 <= len(data):
        opcode = data[position]
        (length,) = struct.unpack_from("<Q", data, position + 1)
        if opcode == CHUNK:
            offsets.append(position + 9)
        if length > len(data):
            break
        position += 9 + length
    return offsets


def plot(path: Path, tmp_path: Path, capsys) -> tuple[int, str, str]:
    code = main(["plot", str(path), "-o", str(tmp_path / "picture.png")])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def check_outcome(code: int, out: str, err: str, tmp_path: Path) -> None:
    assert "Traceback" not in out + err
    if code == 0:
        assert (tmp_path / "picture.png").is_file()
    else:
        assert code == 2 and len(err.strip().splitlines()) == 1, (code, err)
        assert err.startswith("ladder: "), err


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> bytes:
    return write_recording(tmp_path_factory.mktemp("good") / "good.mcap").read_bytes()


def test_the_good_recording_reads_whole(good: bytes, tmp_path: Path):
    path = tmp_path / "run.mcap"
    path.write_bytes(good)
    data = read_recording(path)
    assert data.problems == [] and len(data.loops["Control"].times) == 40


@pytest.mark.timeout(120)
def test_twenty_one_byte_flips_each_plot_what_can_be_read_or_say_why_not(good: bytes, tmp_path: Path, capsys):
    draw = random.Random(20261222)
    outcomes = []
    for _ in range(20):
        damaged = bytearray(good)
        where = draw.randrange(MAGIC, len(good) - MAGIC)
        damaged[where] ^= 0xFF
        path = tmp_path / "run.mcap"
        path.write_bytes(bytes(damaged))
        code, out, err = plot(path, tmp_path, capsys)
        check_outcome(code, out, err, tmp_path)
        outcomes.append(code)
    print(f"exit codes of 20 flipped recordings: {outcomes}")


@pytest.mark.timeout(60)
@pytest.mark.parametrize("claimed", [2**40, 2**63 - 1], ids=["2^40", "2^63"])
def test_a_chunk_claiming_a_huge_size_is_read_up_to_it(good: bytes, tmp_path: Path, capsys, claimed: int):
    damaged = bytearray(good)
    middle = chunk_offsets(good)[20]
    struct.pack_into("<Q", damaged, middle - 8, claimed)  # the chunk record's length
    path = tmp_path / "run.mcap"
    path.write_bytes(bytes(damaged))
    code, out, err = plot(path, tmp_path, capsys)
    check_outcome(code, out, err, tmp_path)
    assert code == 0 and "ends early" in out + err, (out, err)


@pytest.mark.timeout(60)
def test_bad_lz4_is_read_up_to_it(tmp_path: Path, capsys):
    path = write_recording(tmp_path / "lz4.mcap", compression="lz4")
    data = bytearray(path.read_bytes())
    chunk = chunk_offsets(bytes(data))[20]
    for offset in range(chunk + 40, chunk + 60):  # inside the compressed records
        data[offset] ^= 0x5A
    path.write_bytes(bytes(data))
    code, out, err = plot(path, tmp_path, capsys)
    check_outcome(code, out, err, tmp_path)


def test_a_message_of_the_wrong_shape_is_left_out_and_said(tmp_path: Path, capsys):
    path = write_recording(tmp_path / "shape.mcap", fields_message=[1, 2, 3])
    data = read_recording(path)
    assert any("could not be read" in problem for problem in data.problems), data.problems
    code, out, err = plot(path, tmp_path, capsys)
    assert code == 0 and "could not be read" in out, out


def test_a_folder_and_a_fifo_are_no_recordings(tmp_path: Path, capsys):
    folder = tmp_path / "x.mcap"
    folder.mkdir()
    code, out, err = plot(folder, tmp_path, capsys)
    check_outcome(code, out, err, tmp_path)
    assert code == 2 and "not a regular file" in err
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    code, out, err = plot(fifo, tmp_path, capsys)  # would block forever were it opened
    assert code == 2 and "not a regular file" in err, err
