"""The MCAP stream of a recording: JSON messages on channels with JSON schemas, in rotating parts.

Every part is a whole MCAP file (header, chunks compressed with zstd, summary and index, footer)
that Foxglove and the ``mcap`` reader open on its own: each part carries every schema and
channel it uses and the run's metadata (``ladder.recording``: the run id and the part's number;
``ladder.run``: the cart, its fields and loops; ``ladder.origin``: when the loops started, once
known). The last part ends with ``ladder.end`` (loop statistics, what the recording dropped).

Chunks close at ``chunk_bytes`` (uncompressed) or every ``flush_s`` seconds, whichever comes
first, so a process that dies leaves all but its last seconds readable. Only one thread writes.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

from ladder.recording.files import PartFiles

logger = logging.getLogger("ladder.recording")

#: Chunk size (uncompressed) and the longest a chunk stays open; a part ends at the first
#: chunk boundary past its size limit.
CHUNK_BYTES = 256 * 1024
FLUSH_S = 5.0
LIBRARY = "ladder"


def _mcap() -> Any:
    try:
        from mcap import writer
    except ImportError:
        from ladder.errors import LadderError

        raise LadderError("recording needs the mcap package, which is not installed: pip install mcap") from None
    return writer


def compact_json(value: Any) -> bytes:
    """``value`` as compact JSON (NaN and infinities as null: JSON has no such numbers)."""
    try:
        return json.dumps(value, separators=(",", ":"), allow_nan=False, default=str).encode()
    except ValueError:
        return json.dumps(_without_nan(value), separators=(",", ":"), default=str).encode()


def _without_nan(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {key: _without_nan(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_without_nan(item) for item in value]
    return value


class McapStream:
    """Writes a recording's MCAP parts (see the module docstring)."""

    def __init__(
        self,
        files: PartFiles,
        run_id: str,
        *,
        chunk_bytes: int = CHUNK_BYTES,
        flush_s: float = FLUSH_S,
    ) -> None:
        self.files = files
        self.run_id = run_id
        max_bytes = files.rotation.max_bytes
        # A small size limit (a test's) gets small chunks, so a part ends near its limit.
        self.chunk_bytes = chunk_bytes if max_bytes is None else max(4096, min(chunk_bytes, max_bytes // 4))
        self.flush_s = flush_s
        self._schemas: dict[str, tuple[str, bytes]] = {}  # topic -> (schema name, JSON schema)
        self._metadata: dict[str, dict[str, str]] = {}
        self._writer: Any = None
        self._file: IO[bytes] | None = None
        self._channel_ids: dict[str, int] = {}
        self._schema_ids: dict[tuple[str, bytes], int] = {}
        self._sequences: dict[str, int] = {}
        self._part = 0
        self._part_started = 0.0
        self._last_flush = 0.0
        self.finished_bytes = 0
        self.messages = 0
        self.messages_by_topic: dict[str, int] = {}

    # --- what goes in every part ------------------------------------------------------------

    def declare(self, topic: str, schema_name: str, schema: Mapping[str, Any]) -> None:
        """Messages on ``topic`` follow the JSON schema ``schema`` (named ``schema_name``)."""
        self._schemas[topic] = (schema_name, json.dumps(schema, separators=(",", ":")).encode())

    def set_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """Metadata record ``name`` in this part and every later one."""
        self._metadata[name] = dict(values)
        if self._writer is not None:
            self._writer.add_metadata(name, dict(values))

    # --- writing ------------------------------------------------------------------------------

    def open(self) -> None:
        """Begin the first part (an earlier recording of the same name is replaced)."""
        self.files.clear_previous()
        self._open_part()

    def _open_part(self) -> None:
        writer_module = _mcap()
        self._part += 1
        self._file = open(self.files.current, "wb")
        self._writer = writer_module.Writer(self._file, chunk_size=self.chunk_bytes,
                                            compression=writer_module.CompressionType.ZSTD)
        self._writer.start(profile="", library=LIBRARY)
        self._channel_ids = {}
        self._schema_ids = {}
        self._writer.add_metadata("ladder.recording", {"run_id": self.run_id, "part": str(self._part)})
        for name, values in self._metadata.items():
            self._writer.add_metadata(name, values)
        self._part_started = self._last_flush = time.monotonic()

    def _channel(self, topic: str) -> int:
        channel_id = self._channel_ids.get(topic)
        if channel_id is None:
            schema_name, schema = self._schemas[topic]
            schema_id = self._schema_ids.get((schema_name, schema))
            if schema_id is None:
                schema_id = self._writer.register_schema(name=schema_name, encoding="jsonschema", data=schema)
                self._schema_ids[(schema_name, schema)] = schema_id
            channel_id = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)
            self._channel_ids[topic] = channel_id
        return channel_id

    def write(self, topic: str, log_time_ns: int, message: Any) -> None:
        """One message (JSON-encoded here) on a declared topic at ``log_time_ns`` (ns since the epoch)."""
        self.write_encoded(topic, log_time_ns, compact_json(message))

    def write_encoded(self, topic: str, log_time_ns: int, data: bytes) -> None:
        if self._writer is None:
            return
        sequence = self._sequences.get(topic, 0) + 1
        self._sequences[topic] = sequence
        self._writer.add_message(channel_id=self._channel(topic), log_time=log_time_ns, data=data,
                                 publish_time=log_time_ns, sequence=sequence)
        self.messages += 1
        self.messages_by_topic[topic] = self.messages_by_topic.get(topic, 0) + 1

    def maintain(self) -> None:
        """Close the open chunk when it is ``flush_s`` old; start the next part when this one is
        full. Call after each batch of writes."""
        if self._writer is None or self._file is None:
            return
        now = time.monotonic()
        if now - self._last_flush >= self.flush_s:
            self._flush()
            self._last_flush = now
        if self.files.rotation.due(self._file.tell(), now - self._part_started):
            self._close_part(None)
            self.files.retire_current()
            self._open_part()

    def _flush(self) -> None:
        self._writer.flush()  # closes the open chunk and flushes the file (mcap >= 1.5)

    def _close_part(self, final: Mapping[str, Mapping[str, str]] | None) -> None:
        writer, file = self._writer, self._file
        self._writer = self._file = None
        if writer is None or file is None:
            return
        for name, values in (final or {}).items():
            writer.add_metadata(name, dict(values))
        writer.finish()
        self.finished_bytes += file.tell()
        file.close()

    def close(self, final: Mapping[str, Mapping[str, str]] | None = None) -> None:
        """End the last part with the ``final`` metadata records; idempotent."""
        self._close_part(final)

    @property
    def bytes_written(self) -> int:
        """Bytes of every part so far (removed ones included)."""
        current = self._file.tell() if self._file is not None else 0
        return self.finished_bytes + current

    def parts(self) -> list[Path]:
        return self.files.written()
