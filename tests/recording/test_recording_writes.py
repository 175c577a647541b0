"""Every write of an upper IO field from outside the loops is in a recording, once, with who wrote
it: a real dashboard on loopback (HTTP with its token), a bench script's step, a program's own
``write_field``. Read back twice: with the ``mcap`` package's own reader and with ours."""

from __future__ import annotations

import json
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from bench.config import ScriptStep
from ladder import CartDefinition, CartHost, LadderLogic, lower_io, upper_io, use_ladder_logic
from ladder.dashboard import TOKEN_HEADER, start_dashboard
from ladder.errors import FieldValueError
from ladder.recording import Recording, RecordingSettings, read_recording
from ladder.session import run_script

from .ladder_runs import mcap_messages

pytestmark = pytest.mark.timeout(60)
TOKEN = "replay-test-token-41"


class WrittenCart(CartDefinition):
    speed_cmd = upper_io(0.0, minimum=-2.0, maximum=2.0, unit="m/s")
    enabled = upper_io(False)
    speed = lower_io(0.0, unit="m/s")

    @use_ladder_logic(interval_ms=10)
    class Control(LadderLogic["WrittenCart"]):
        def operation(self, iteration: int) -> None:
            self.cart.speed = self.cart.speed_cmd if self.cart.enabled else 0.0


def post(url: str, value: object) -> int:
    request = urllib.request.Request(url, data=json.dumps({"value": value}).encode(), method="POST",
                                     headers={TOKEN_HEADER: TOKEN, "Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=10) as reply:
        return reply.status


def test_each_write_is_one_event_with_its_source_value_and_previous_value(tmp_path: Path) -> None:
    path = tmp_path / "writes.mcap"
    host = CartHost(WrittenCart)
    recording = Recording(host, RecordingSettings(path), recorders=False).start()
    host.start()
    server = start_dashboard(host, ("127.0.0.1", 0), token=TOKEN)
    try:
        began = time.monotonic()
        assert post(f"{server.url}api/fields/speed_cmd", 1.25) == 200
        assert post(f"{server.url}api/fields/enabled", "true") == 200
        run_script(host, [ScriptStep(at_s=0.0, set={"speed_cmd": 0.5, "enabled": False})], time.monotonic(),
                   threading.Event(), recording)
        host.write_field("speed_cmd", -0.5, source="api")
        with pytest.raises(FieldValueError):
            host.write_field("speed_cmd", 9.0, source="api")  # refused: changes nothing, no event
        ended = time.monotonic()
    finally:
        server.stop()
        host.stop()
        recording.stop()

    expected = [("speed_cmd", 1.25, 0.0, "dashboard"), ("enabled", True, False, "dashboard"),
                ("speed_cmd", 0.5, 1.25, "script"), ("enabled", False, True, "script"),
                ("speed_cmd", -0.5, 0.5, "api")]
    # The mcap package's reader: one write event per write, nothing else counted as one.
    events = [event for _, event in mcap_messages(path)["/ladder/events"]]
    writes = [event for event in events if event["kind"] == "write"]
    assert [(e["detail"]["field"], e["detail"]["value"], e["detail"]["previous"], e["detail"]["source"])
            for e in writes] == expected
    # The script's step is also its own summary event, once, naming both values.
    assert [event["detail"] for event in events if event["kind"] == "set"] == [
        {"values": {"speed_cmd": 0.5, "enabled": False}}]
    # Our reader: the same writes, at times within the run, in order.
    data = read_recording(path)
    assert [(w.field, w.value, w.previous, w.source) for w in data.writes] == expected
    times = [write.time for write in data.writes]
    assert times == sorted(times)
    origin_s = data.origin_ns / 1e9 - (time.time() - time.monotonic())  # the loops' start, monotonic
    assert began - origin_s - 0.05 <= times[0] and times[-1] <= ended - origin_s + 0.05, (times, began, ended)
    assert "5 writes" in data.describe()
