"""The CAN log is in time order even when frames reach the log out of their stamps' order.

Seen beside a CPU hog: on ``virtual`` a frame is stamped on its sender's thread before it is
queued, so a sender held up between the two delivered a frame stamped 17 ms before frames already
written, and the log went back in time. Here a sender keeps the stamps it gives its frames
(python-can's ``preserve_timestamps``) and delivers some of them late on purpose.
"""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import can
import pytest

from drivers.canbus import CanBusSettings, open_can_bus
from drivers.canlog import REORDER_S, CanLogRecorder
from ladder.recording import RecorderRequest
from ladder.recording.files import Rotation


@pytest.mark.timeout(60)
def test_frames_delivered_late_are_written_in_time_order_and_none_is_lost(tmp_path: Path):
    channel = f"order-{uuid.uuid4().hex[:8]}"
    recorder = CanLogRecorder(RecorderRequest(tmp_path / "run", Rotation(), {}))
    recorder.start()
    cart_bus = open_can_bus(CanBusSettings(interface="virtual", channel=channel))  # the tapped bus
    late_sender = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    try:
        start = time.time()
        stamps = []
        for number in range(200):
            stamp = start + number * 0.002
            # every tenth frame is held up 30 ms: it arrives after frames stamped later, often
            # after the tap wrote them (it writes every 50 ms)
            delivered_at = stamp + (0.03 if number % 10 == 0 else 0.0)
            stamps.append((delivered_at, stamp, number))
        for delivered_at, stamp, number in sorted(stamps):
            time.sleep(max(0.0, delivered_at - time.time()))  # pacing the sender in real time
            late_sender.send(can.Message(arbitration_id=0x181, data=number.to_bytes(2, "little"),
                                         is_extended_id=False, timestamp=stamp))
        assert 0.03 < REORDER_S
    finally:
        late_sender.shutdown()
        report = recorder.stop()
        cart_bus.shutdown()
    frames = list(can.LogReader(tmp_path / f"run.{channel}.log"))
    numbers = [int.from_bytes(frame.data, "little") for frame in frames]
    assert sorted(numbers) == list(range(200)), "a frame lost or written twice"
    times = [frame.timestamp for frame in frames]
    assert times == sorted(times)
    assert numbers == list(range(200))
    assert report["frames"] == {f"virtual:{channel}": 200}
