"""Recording a scenario run (its picture from the recording is the scenario's own timeline) and a
``ladder run`` of the Modbus cart against its simulator in a process of its own."""

from __future__ import annotations

import json
import re
import sys
import textwrap
from pathlib import Path

import pytest

from ladder.recording import existing_parts
from ladder.recording.reader import read_recording
from ladder.scenario import run_scenario
from tests.support import start_ready_process

from .ladder_runs import CONFIGS, REPO, mcap_messages, run_ladder

SCENARIO = textwrap.dedent(f"""
    [scenario]
    name = "left heartbeat lost, recorded"
    cart = "diff_drive"
    config = "{CONFIGS / 'diff_drive.bench.toml'}"
    duration_s = 3.5

    [[step]]
    at_s = 0.3
    set = {{ linear_velocity_cmd = 0.5 }}

    [[step]]
    at_s = 1.2
    fault = {{ simulator = "can", device = "left", kind = "heartbeat_stop", for_s = 1.0 }}
    expect = {{ toast = "drive lost", within_s = 1.0 }}
""")


@pytest.mark.timeout(120)
def test_a_recorded_scenario_reads_back_as_the_timeline_the_scenario_judged(tmp_path: Path):
    path = tmp_path / "lost.scenario.toml"
    path.write_text(SCENARIO)
    result = run_scenario(path, record=tmp_path / "lost.mcap")
    assert result.passed, result.report()
    assert result.recording is not None and result.recording.problems == []

    data = read_recording(tmp_path / "lost.mcap")
    judged = result.timeline
    # Faults and their ends, writes: the same events at the same times (one clock, one origin).
    assert [(e.kind, e.step, e.text) for e in data.timeline.events if e.kind not in ("start", "stop", "write")] == \
           [(e.kind, e.step, e.text) for e in judged.events]
    # The step's write, once, as the scenario made it.
    assert [(w.field, w.value, w.previous, w.source) for w in data.writes] == [
        ("linear_velocity_cmd", 0.5, 0.0, "scenario")]
    assert len(data.timeline.fault_spans()) == len(judged.fault_spans()) == 1
    for recorded, seen in zip(data.timeline.fault_spans(), judged.fault_spans()):
        assert (recorded.device, recorded.kind) == (seen.device, seen.kind)
        assert recorded.start == pytest.approx(seen.start, abs=1e-3)
        assert recorded.end == pytest.approx(seen.end, abs=1e-3)
    assert [toast.text for toast in data.timeline.toasts] == [toast.text for toast in judged.toasts]
    assert any("drive lost" in toast.text for toast in judged.toasts)
    for recorded, seen in zip(data.timeline.toasts, judged.toasts):
        assert recorded.time == pytest.approx(seen.time, abs=2e-3)
    # The devices the scenario sampled went to the recording too.
    judged_velocity = judged.series["can:left.commanded_velocity"]
    recorded_velocity = data.timeline.series["can:left.commanded_velocity"]
    assert len(recorded_velocity) == len(judged_velocity)
    assert [value for _, value in recorded_velocity] == [value for _, value in judged_velocity]
    assert data.run["scenario"] == "left heartbeat lost, recorded" and data.run["command"] == "scenario"
    # While the drive was lost its wheel's speed was unknown: null in the file (the schema says a
    # lower IO field may be), None read back, and only while the drive was lost (the recorder
    # samples fields on its own clock, so its samples are not the scenario's).
    (lost,) = data.timeline.fault_spans()
    for series in (data.timeline.series["left_wheel_mps"], judged.series["left_wheel_mps"]):
        unknown_at = [time for time, value in series if value is None]
        assert unknown_at and any(isinstance(value, float) for _, value in series)
        assert lost.start <= min(unknown_at) and max(unknown_at) <= lost.end + 1.0, (unknown_at, lost)
    from mcap.reader import make_reader

    with open(tmp_path / "lost.mcap", "rb") as file:
        reader = make_reader(file)
        schemas = {channel.topic: reader.get_summary().schemas[channel.schema_id]
                   for channel in reader.get_summary().channels.values()}
        fields_topic = next(topic for topic in schemas if "field" in topic)
        field_schema = json.loads(schemas[fields_topic].data)
    assert field_schema["properties"]["left_wheel_mps"]["type"] == ["number", "null"]
    assert field_schema["properties"]["linear_velocity_cmd"]["type"] == "number"  # upper IO: always known
    raw_samples = [message for _, message in mcap_messages(tmp_path / "lost.mcap")[fields_topic]]
    assert any(message.get("left_wheel_mps", 0.0) is None for message in raw_samples)

    picture = run_ladder("plot", tmp_path / "lost.mcap", "-o", tmp_path / "lost.png")
    assert picture.returncode == 0, picture
    assert (tmp_path / "lost.png").stat().st_size > 30_000


@pytest.mark.timeout(120)
def test_ladder_bench_scenario_records_each_scenario(tmp_path: Path):
    path = tmp_path / "lost.scenario.toml"
    path.write_text(SCENARIO)
    run = run_ladder("bench", "--scenario", path, "--record", tmp_path / "recordings")
    assert run.returncode == 0, run
    recording = tmp_path / "recordings" / "lost.mcap"
    assert f"recording {recording}" in run.stdout
    events = [event for _, event in mcap_messages(recording)["/ladder/events"]]
    assert [event["kind"] for event in events] == ["start", "write", "set", "fault", "fault_end", "stop"]
    assert events[1]["detail"] == {"field": "linear_velocity_cmd", "value": 0.5, "previous": 0.0, "source": "scenario"}
    assert events[3]["detail"] == {"device": "can:left", "fault": "heartbeat_stop", "ends": "heartbeat_resume",
                                   "arguments": {}}


@pytest.mark.timeout(120)
def test_ladder_run_records_a_modbus_cart_with_no_can_log(tmp_path: Path):
    bench_config = CONFIGS / "modbus_vfd.bench.toml"
    peers = start_ready_process(
        [sys.executable, "-m", "bench", "peers", "--config", str(bench_config)],
        cwd=REPO, name="simulated VFD",
    )
    try:
        port = int(re.search(r'"port": (\d+)', peers.wait_for_line("ready", 20)).group(1))
        config = tmp_path / "cart.toml"
        config.write_text(bench_config.read_text().replace('"${vfd.port}"', str(port)))
        record = tmp_path / "vfd.mcap"
        run = run_ladder("run", f"{REPO}/tests/carts/moving_vfd_cart.py:MovingVfdCart", "--config", config,
                         "--duration", "3", "--record", record, summary=tmp_path / "summary.json")
    finally:
        peers.stop()
    assert run.returncode == 0, run
    messages = mcap_messages(record)
    ticks = [tick for _, tick in messages["/ladder/loops/Control"]]
    assert len(ticks) == run.summary["loops"]["Control"]["ticks"]
    speeds = [fields["speed"] for _, fields in messages["/ladder/fields"]]
    assert speeds[0] == pytest.approx(0.0, abs=0.01) and speeds[-1] == pytest.approx(0.5, abs=0.05)
    assert {"vfd", "bms"} <= set(messages["/ladder/diagnostics"][-1][1]["devices"])
    # No CAN bus opened: the CAN recorder wrote nothing, and says so.
    assert run.summary["recording"]["recorders"]["can"]["summary"] == "no CAN bus opened"
    assert existing_parts(record) == [record] and sorted(p.name for p in tmp_path.iterdir()) == \
           ["cart.toml", "summary.json", "vfd.mcap"]
    assert read_recording(record).run["command"] == "run"


FAILING_INIT_CART = textwrap.dedent("""
    from ladder import CartDefinition, LadderLogic, use_ladder_logic

    class Cart(CartDefinition):
        def init(self):
            self.toast("connecting to the drives")
            raise ConnectionError("drive 1 does not answer")

        @use_ladder_logic(interval_ms=20)
        class Control(LadderLogic["Cart"]):
            def operation(self, iteration):
                pass
""")


@pytest.mark.timeout(60)
def test_a_run_whose_init_fails_still_leaves_a_whole_recording_of_what_it_said(tmp_path: Path):
    plugin = tmp_path / "failing_cart.py"
    plugin.write_text(FAILING_INIT_CART)
    config = tmp_path / "cart.toml"
    config.write_text("")
    record = tmp_path / "failed.mcap"
    run = run_ladder("run", f"{plugin}:Cart", "--config", config, "--duration", "5", "--record", record)
    assert run.returncode == 1, run
    messages = mcap_messages(record)  # a whole file: the mcap reader opens it
    assert [toast["message"] for _, toast in messages["/ladder/toasts"]] == [
        "connecting to the drives", "init() failed: drive 1 does not answer"]
    assert "/ladder/loops/Control" not in messages and "/ladder/fields" not in messages
    data = read_recording(record)
    assert data.problems == [] and data.loops["Control"].times == []
