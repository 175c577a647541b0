"""``ladder bench diff_drive --duration 3 --record run.mcap``, read back from outside: the MCAP file
with the ``mcap`` package's reader (every message checked against its channel's JSON schema with
``jsonschema``), the CAN log with python-can's ``LogReader`` and can-utils' ``log2asc``, and
``ladder plot`` drawing it. What the recording holds is judged against what the run reported on
its own (the summary's per-loop tick counts and lateness maximum, kept by the loops' statistics).
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import jsonschema
import pytest
from mcap.reader import make_reader

from .ladder_runs import LadderRun, low_battery_bench_config, mcap_messages, run_ladder

DURATION_S = 3.0
LOOPS = {"Control": 50.0, "Battery": 5.0, "Diagnostics": 1.0}
TOPICS = {"/ladder/fields", "/ladder/loops/Control", "/ladder/loops/Battery", "/ladder/loops/Diagnostics",
          "/ladder/toasts", "/ladder/diagnostics", "/ladder/events", "/ladder/devices"}
#: foxglove.Log as Foxglove's schema reference defines it: field -> JSON type; level is the
#: LogLevel enum UNKNOWN 0, DEBUG 1, INFO 2, WARNING 3, ERROR 4, FATAL 5.
FOXGLOVE_LOG = {"timestamp": dict, "level": int, "message": str, "name": str, "file": str, "line": int}
FOXGLOVE_WARNING = 3
#: CAN ids of the bench: what the cart sends and what the simulated nodes (drives 1, 2; BMS 10) send.
SYNC = 0x080
SENT_BY_CART = {SYNC: "SYNC", 0x201: "RPDO1 drive 1", 0x202: "RPDO1 drive 2", 0x77F: "controller heartbeat",
                0x601: "SDO request drive 1"}
SENT_BY_NODES = {0x181: "TPDO1 drive 1", 0x182: "TPDO1 drive 2", 0x701: "heartbeat drive 1",
                 0x702: "heartbeat drive 2", 0x18A: "TPDO1 BMS", 0x581: "SDO answer drive 1"}


@dataclass
class Recorded:
    folder: Path
    run: LadderRun
    messages: dict[str, list[tuple[int, dict[str, Any]]]]

    @property
    def mcap(self) -> Path:
        return self.folder / "run.mcap"

    @property
    def can_log(self) -> Path:
        return self.folder / "run.diff-drive-bench.log"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    folder = tmp_path_factory.mktemp("bench-recording")
    config = low_battery_bench_config(folder)
    run = run_ladder("bench", "diff_drive", "--config", config, "--duration", DURATION_S, "--no-dashboard",
                     "--record", folder / "run.mcap", summary=folder / "summary.json")
    assert run.returncode == 0, run
    assert run.summary is not None and run.summary["recording"] is not None, run
    return Recorded(folder, run, mcap_messages(folder / "run.mcap"))


@pytest.mark.timeout(120)
def test_the_mcap_file_has_every_channel_with_a_json_schema_its_messages_follow(recorded: Recorded):
    with open(recorded.mcap, "rb") as file:
        reader = make_reader(file)
        summary = reader.get_summary()
        assert summary is not None  # a whole file: summary, index and footer written
        channels = {channel.topic: channel for channel in summary.channels.values()}
        assert set(channels) == TOPICS
        validators = {}
        for topic, channel in channels.items():
            assert channel.message_encoding == "json"
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            document = json.loads(schema.data)
            jsonschema.validators.validator_for(document).check_schema(document)
            validators[topic] = jsonschema.validators.validator_for(document)(document)
        counted = 0
        for _schema, channel, message in reader.iter_messages():
            validators[channel.topic].validate(json.loads(message.data))
            # Foxglove's time: nanoseconds since the epoch, within the run's wall-clock span.
            assert recorded.run.began_ns <= message.log_time <= recorded.run.ended_ns
            counted += 1
    assert counted == sum(summary.statistics.channel_message_counts.values()) > 300
    assert summary.schemas[channels["/ladder/toasts"].schema_id].name == "foxglove.Log"


@pytest.mark.timeout(120)
def test_every_tick_of_every_loop_is_in_the_recording_with_the_lateness_the_loop_measured(recorded: Recorded):
    summary = recorded.run.summary
    for name, rate in LOOPS.items():
        ticks = [message for _, message in recorded.messages[f"/ladder/loops/{name}"]]
        reported = summary["loops"][name]
        assert len(ticks) == reported["ticks"], name
        assert len(ticks) >= rate * summary["ran_s"] * 0.9, name
        assert [tick["tick"] for tick in ticks] == list(range(1, len(ticks) + 1)), name
        assert [tick["iteration"] for tick in ticks] == list(range(len(ticks))), name
        # The loop's own statistics kept the same maximum (to the recording's 0.1 us rounding).
        assert max(tick["lateness_ms"] for tick in ticks) == pytest.approx(reported["lateness"]["max_ms"], abs=2e-4)
        assert sum(tick["overrun"] for tick in ticks) == reported["overruns"], name
        assert not any(tick["failed"] for tick in ticks)
    assert summary["recording"]["dropped_ticks"] == {name: 0 for name in LOOPS}


@pytest.mark.timeout(120)
def test_fields_are_sampled_at_the_loop_rate_and_show_the_bench_script(recorded: Recorded):
    samples = recorded.messages["/ladder/fields"]
    ran_s = recorded.run.summary["ran_s"]
    control_running_s = recorded.run.summary["loops"]["Control"]["running_s"]  # a sample a tick
    assert 50 * ran_s * 0.75 <= len(samples) <= 50 * control_running_s + 3
    assert set(samples[0][1]) == set(recorded.run.summary["fields"])
    events = [(time, event) for time, event in recorded.messages["/ladder/events"]]
    kinds = [event["kind"] for _, event in events]
    assert kinds[0] == "start" and kinds[-1] == "stop" and "set" in kinds
    start_ns = events[0][0]
    (set_ns, set_event), = [(time, event) for time, event in events if event["kind"] == "set"]
    assert set_event["detail"]["values"] == {"linear_velocity_cmd": 0.5, "angular_velocity_cmd": 0.0}
    assert (set_ns - start_ns) / 1e9 == pytest.approx(1.0, abs=0.3)  # the script's at_s = 1.0
    before = [fields["linear_velocity_cmd"] for time, fields in samples if time < set_ns]
    after = [fields["linear_velocity_cmd"] for time, fields in samples if time > set_ns + 50_000_000]
    assert before and set(before) == {0.0} and after and set(after) == {0.5}
    # The final sample is the state at the end that the summary reports too.
    assert samples[-1][1]["linear_velocity_cmd"] == recorded.run.summary["fields"]["linear_velocity_cmd"]


@pytest.mark.timeout(120)
def test_toasts_are_foxglove_log_lines_and_diagnostics_come_once_a_second(recorded: Recorded):
    toasts = [message for _, message in recorded.messages["/ladder/toasts"]]
    low = [toast for toast in toasts if toast["message"].startswith("battery low")]
    assert low, toasts
    for name, kind in FOXGLOVE_LOG.items():
        assert isinstance(low[0][name], kind), name
    assert low[0]["level"] == FOXGLOVE_WARNING
    assert set(low[0]["timestamp"]) == {"sec", "nsec"}
    assert any("battery low" in text for text in recorded.run.summary["toasts"])

    diagnostics = recorded.messages["/ladder/diagnostics"]
    ran_s = recorded.run.summary["ran_s"]
    assert ran_s - 1 <= len(diagnostics) <= ran_s + 3
    devices = diagnostics[-2][1]["devices"]  # the last while the loops ran (then one after shutdown())
    assert {"left", "right", "bms", "can virtual:diff-drive-bench"} == set(devices)
    assert all("state" in values for values in devices.values())
    device_samples = recorded.messages["/ladder/devices"]
    assert len(device_samples) >= 10 * ran_s * 0.5  # the bench's simulated devices at 10 Hz
    assert {"can:left", "can:right", "can:bms"} <= set(device_samples[-1][1]["devices"])


@pytest.mark.timeout(120)
def test_the_can_log_holds_every_frame_sent_and_received(recorded: Recorded, require_log2asc: str):
    frames = list(can.LogReader(recorded.can_log))
    ids = [frame.arbitration_id for frame in frames]
    for can_id, what in {**SENT_BY_CART, **SENT_BY_NODES}.items():
        assert can_id in ids, f"no {what} (0x{can_id:03X}) in the CAN log"
    # Every SYNC the cart's network sent (one per Control tick, a few more while its drives
    # close), as its own count says after shutdown(): the log began before init() and ended after.
    network = recorded.messages["/ladder/diagnostics"][-1][1]["devices"]["can virtual:diff-drive-bench"]
    assert network["state"] == "closed"
    assert ids.count(SYNC) == network["syncs_sent"] > recorded.run.summary["loops"]["Control"]["ticks"]
    assert ids.index(0x601) < ids.index(SYNC)  # the drives' SDO configuration came first
    times = [frame.timestamp for frame in frames]
    assert times == sorted(times)
    assert recorded.run.began_ns / 1e9 <= times[0] and times[-1] <= recorded.run.ended_ns / 1e9
    reported = recorded.run.summary["recording"]["recorders"]["can"]
    assert reported["frames"] == {"virtual:diff-drive-bench": len(frames)}
    # can-utils reads the log as well: one ASC line per frame.
    converted = subprocess.run([require_log2asc, "-I", str(recorded.can_log), "diff-drive-bench"],
                               capture_output=True, text=True, timeout=30, check=True).stdout
    frame_lines = [line for line in converted.splitlines() if " Rx " in line or " Tx " in line]
    assert len(frame_lines) == len(frames)
    assert sum(" 80 " in f" {line.split()[2]} " for line in frame_lines) == ids.count(SYNC)


@pytest.mark.timeout(120)
def test_ladder_plot_draws_the_recording(recorded: Recorded):
    picture = recorded.folder / "run.png"
    plot = run_ladder("plot", recorded.mcap, "-o", picture)
    assert plot.returncode == 0, plot
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and picture.stat().st_size > 30_000
    ticks = recorded.run.summary["loops"]["Control"]["ticks"]
    assert f"loop Control: {ticks} ticks" in plot.stdout
    assert f"timeline picture: {picture}" in plot.stdout
    # Series by name or pattern; a name the recording lacks is refused, naming what there is.
    chosen = run_ladder("plot", recorded.mcap, "-o", recorded.folder / "chosen.png",
                        "--fields", "linear_velocity*", "loop:*.lateness_ms", "--start", "0.5", "--end", "2.5")
    assert chosen.returncode == 0, chosen
    wrong = run_ladder("plot", recorded.mcap, "--fields", "no_such_field")
    assert wrong.returncode == 2
    assert "no_such_field" in wrong.stderr and "linear_velocity_cmd" in wrong.stderr
    assert not (recorded.folder / "run.mcap.png").exists()


@pytest.mark.timeout(120)
def test_the_run_prints_what_was_recorded_and_its_cost(recorded: Recorded):
    lines = [line for line in recorded.run.stdout.splitlines() if line.startswith("recording ")]
    assert len(lines) == 1 and str(recorded.mcap) in lines[0] and "% of one core" in lines[0], recorded.run.stdout
    report = recorded.run.summary["recording"]
    assert set(report["files"]) == {str(recorded.mcap), str(recorded.can_log)}
    assert report["bytes"] == recorded.mcap.stat().st_size + recorded.can_log.stat().st_size
    assert report["messages"]["/ladder/loops/Control"] == len(recorded.messages["/ladder/loops/Control"])
    assert 0 < report["cpu_s"] < recorded.run.summary["ran_s"]
