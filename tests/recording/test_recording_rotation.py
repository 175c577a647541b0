"""A recording's size bound: parts rotated at a size or an age, the oldest removed past a count,
and the parts of a run read back together as the whole run."""

from __future__ import annotations

from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from ladder.errors import LadderError
from ladder.recording import Rotation, existing_parts
from ladder.recording.files import PartFiles
from ladder.recording.reader import read_recording

from .ladder_runs import in_process_bench_config, mcap_messages, run_ladder


def test_parts_are_numbered_in_the_order_written_and_the_oldest_removed_past_keep(tmp_path: Path):
    files = PartFiles(tmp_path / "run.can0.log", Rotation(max_bytes=10, keep=2))
    written = []
    for number in range(1, 5):
        files.current.write_text(f"part {number}")
        written.append(files.retire_current())
    files.current.write_text("part 5")
    assert [path.name for path in written] == [f"run.can0.000{n}.log" for n in range(1, 5)]
    assert [path.name for path in existing_parts(files.path)] == ["run.can0.0003.log", "run.can0.0004.log",
                                                                  "run.can0.log"]
    assert [path.read_text() for path in existing_parts(files.path)] == ["part 3", "part 4", "part 5"]
    assert files.removed == written[:2]
    # A new recording of the same name replaces the earlier one whole.
    again = PartFiles(tmp_path / "run.can0.log", Rotation())
    assert len(again.clear_previous()) == 3
    assert existing_parts(again.path) == []


def test_rotation_is_due_at_the_size_or_the_age_given():
    assert Rotation(max_bytes=100).due(100, 0.0) and not Rotation(max_bytes=100).due(99, 1e9)
    assert Rotation(max_bytes=None, max_age_s=60).due(0, 60.0)
    assert not Rotation(max_bytes=None, max_age_s=None).due(10**12, 1e9)
    for bad in ({"max_bytes": 0}, {"max_age_s": -1.0}, {"keep": -1}):
        with pytest.raises(ValueError):
            Rotation(**bad)


@pytest.mark.timeout(120)
def test_a_recording_rotated_at_a_tiny_size_is_whole_across_its_parts(tmp_path: Path):
    record = tmp_path / "run.mcap"
    run = run_ladder("bench", "diff_drive", "--config", in_process_bench_config(tmp_path), "--duration", "3",
                     "--no-dashboard", "--record", record,
                     "--record-max-mb", "0.012", "--record-keep", "1000", summary=tmp_path / "summary.json")
    assert run.returncode == 0, run
    parts = existing_parts(record)
    assert len(parts) >= 3, parts
    run_ids = set()
    serials: list[int] = []
    for part in parts:  # each part is a whole MCAP file: it opens on its own, summary and all
        with open(part, "rb") as file:
            reader = make_reader(file)
            assert reader.get_summary() is not None
            run_ids.add(next(m.metadata["run_id"] for m in reader.iter_metadata() if m.name == "ladder.recording"))
        serials += [tick["tick"] for _, tick in mcap_messages(part).get("/ladder/loops/Control", [])]
        # A part ends at the first chunk past the limit: the limit plus at most a chunk and the summary.
        assert part.stat().st_size < 12_000 + 12_000, part
    assert len(run_ids) == 1
    ticks = run.summary["loops"]["Control"]["ticks"]
    assert serials == list(range(1, ticks + 1))  # every tick once, in order, across the parts

    logs = existing_parts(tmp_path / "run.diff-drive-bench.log")
    assert len(logs) >= 3, logs
    parts_frames = [list(can.LogReader(log)) for log in logs]
    frames = [frame for part_frames in parts_frames for frame in part_frames]
    for part_frames in parts_frames:  # in time order within a part, the parts one after another
        times = [frame.timestamp for frame in part_frames]
        assert times == sorted(times)
    firsts = [part_frames[0].timestamp for part_frames in parts_frames]
    assert firsts == sorted(firsts)
    assert len(frames) == run.summary["recording"]["recorders"]["can"]["frames"]["virtual:diff-drive-bench"]
    syncs = sum(frame.arbitration_id == 0x080 for frame in frames)
    after_shutdown = mcap_messages(parts[-1])["/ladder/diagnostics"][-1][1]["devices"]
    assert syncs == after_shutdown["can virtual:diff-drive-bench"]["syncs_sent"]
    assert set(run.summary["recording"]["files"]) == {str(path) for path in [*parts, *logs]}

    # Read back as one run: every tick, and the time axis from the loops' start.
    data = read_recording(record)
    assert data.parts == parts and data.problems == []
    assert len(data.loops["Control"].times) == ticks
    assert data.loops["Control"].times[0] == pytest.approx(0.0, abs=0.1)

    # Only the newest parts kept: the reader says the start is missing, and reads the rest.
    for part in parts[:2]:
        part.unlink()
    trimmed = read_recording(record)
    assert any("removed by rotation" in problem for problem in trimmed.problems), trimmed.problems
    assert 0 < len(trimmed.loops["Control"].times) < ticks


def test_a_recording_cut_short_is_read_up_to_where_it_ends(tmp_path: Path):
    """The process died before closing the file: what its closed chunks hold is read."""
    from ladder.recording.mcapfile import McapStream

    stream = McapStream(PartFiles(tmp_path / "cut.mcap", Rotation(max_bytes=None)), "run-1", flush_s=0.0)
    stream.declare("/ladder/events", "ladder.Event", {"type": "object"})
    stream.open()
    for number in range(200):
        stream.write("/ladder/events", 1_000_000_000 + number * 1_000_000,
                     {"kind": "set", "text": f"event {number}", "step": number, "detail": {}})
        stream.maintain()  # flush_s=0: every message closes its chunk, as a long run's would
    stream.close()
    whole = (tmp_path / "cut.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(whole[: len(whole) // 2])
    data = read_recording(tmp_path / "cut.mcap")
    assert any("ends early" in problem for problem in data.problems), data.problems
    texts = [event.text for event in data.timeline.events]
    assert 20 < len(texts) < 200 and texts == [f"event {n}" for n in range(len(texts))]


def test_a_bad_recording_path_is_refused_before_anything_runs(tmp_path: Path):
    for arguments, expected in (
        (["--record", tmp_path / "run.txt"], "expected a file name ending in .mcap"),
        (["--record", tmp_path / "missing" / "run.mcap"], "no such folder"),
        (["--record", tmp_path / "run.mcap", "--record-option", "can.colour=red"], "has no option 'colour'"),
        (["--record", tmp_path / "run.mcap", "--record-option", "can.format=pcap"], "unknown CAN log format"),
        (["--record", tmp_path / "run.mcap", "--record-option", "nobody.x=1"], "no recorder offers"),
        (["--record", tmp_path / "run.mcap", "--record-max-mb", "-1"], "--record-max-mb"),
    ):
        run = run_ladder("bench", "diff_drive", "--duration", "1", "--no-dashboard", *arguments, timeout=60)
        assert run.returncode == 2, (arguments, run)
        assert expected in run.stderr, (arguments, run.stderr)
        assert "simulator" not in run.stderr and "opened CAN bus" not in run.stderr
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(LadderError, match="no such recording"):
        read_recording(tmp_path / "nothing.mcap")
