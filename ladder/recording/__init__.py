"""Recordings of a run: the cart's IO fields, every loop tick's timing, toasts, diagnostics and
events in an MCAP file that Foxglove opens, and, through the ``ladder.recorders`` entry point
group, logs other packages write beside it (``drivers.canlog``: the raw CAN frames).

``ladder run|bench --record R.mcap`` records; ``ladder plot R.mcap`` draws the run's timeline as a
scenario run's picture. From Python: :class:`Recording` (``start()`` before the host starts,
``stop()`` after it stopped) and :func:`read_recording`.
"""

from ladder.recording.files import DEFAULT_KEEP, DEFAULT_MAX_BYTES, Rotation, existing_parts
from ladder.recording.reader import RecordedFault, RecordedWrite, RecordingData, read_recording
from ladder.recording.recorder import (
    TOPIC_DEVICES,
    TOPIC_DIAGNOSTICS,
    TOPIC_EVENTS,
    TOPIC_FIELDS,
    TOPIC_LOOPS,
    TOPIC_TOASTS,
    RecorderRequest,
    Recording,
    RecordingReport,
    RecordingSettings,
    check_settings,
)

__all__ = [
    "DEFAULT_KEEP",
    "DEFAULT_MAX_BYTES",
    "TOPIC_DEVICES",
    "TOPIC_DIAGNOSTICS",
    "TOPIC_EVENTS",
    "TOPIC_FIELDS",
    "TOPIC_LOOPS",
    "TOPIC_TOASTS",
    "RecordedFault",
    "RecordedWrite",
    "RecorderRequest",
    "RecordingData",
    "Recording",
    "RecordingReport",
    "RecordingSettings",
    "Rotation",
    "check_settings",
    "existing_parts",
    "read_recording",
]
