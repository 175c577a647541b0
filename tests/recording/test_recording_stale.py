"""A field going stale is recorded: an event of kind "stale" on /ladder/events at the time the
host set its default, read back into the timeline and named in the recording's description; the
lift is the next write."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import pytest

from ladder import CartDefinition, CartHost, LadderLogic, lower_io, upper_io, use_ladder_logic
from ladder.recording import Recording, RecordingSettings
from ladder.recording.reader import read_recording

pytestmark = pytest.mark.timeout(60)


class RemoteCart(CartDefinition):
    speed_cmd = upper_io(0.0, unit="m/s", stale_after_ms=150)
    speed = lower_io(0.0, unit="m/s")

    def init(self) -> None:
        self.went_stale = threading.Event()

    def on_stale(self, field_name: str, last_value: Any) -> None:
        self.went_stale.set()

    @use_ladder_logic(interval_ms=10)
    class Control(LadderLogic["RemoteCart"]):
        def operation(self, iteration: int) -> None:
            self.cart.speed = self.cart.speed_cmd


def test_a_field_gone_stale_is_a_stale_event_in_the_recording(tmp_path: Path) -> None:
    path = tmp_path / "stale.mcap"
    host = CartHost(RemoteCart)
    recording = Recording(host, RecordingSettings(path), recorders=False).start()
    try:
        host.start()
        write = host.write_field("speed_cmd", 0.8, source="test")
        assert host.cart.went_stale.wait(10)
        loops_started_ns = min(runner.origin_ns for runner in host.runners)
        host.write_field("speed_cmd", 0.4, source="test")  # lifts it; not stale again before the stop
    finally:
        host.stop()
        recording.stop()
    data = read_recording(path)
    stale = [event for event in data.timeline.events if event.kind == "stale"]
    assert [(event.text, event.detail) for event in stale] == [(
        "speed_cmd stale: no write for 150 ms; reads its default 0.0",
        {"field": "speed_cmd", "last_value": 0.8, "default": 0.0, "stale_after_ms": 150.0},
    )]
    # On the recording's time axis (seconds since the loops started), no sooner than 150 ms after the write.
    written_s = (write.time_ns - loops_started_ns) / 1e9
    assert abs(written_s) < 5  # one time axis: the write came right after the start
    assert written_s + 0.150 <= stale[0].time + 1e-6
    assert f": {stale[0].text}" in data.describe()
    assert {"name": "speed_cmd", "kind": "upper_io", "unit": "m/s", "type": "float", "description": "",
            "stale_after_ms": 150.0} in data.fields
