"""The flight log: one MCAP file per flight, JSON channels with JSON schemas (Foxglove shows them).

Channels:

- /tick        every tick: the caller's record (times and ages of the inputs, the policy's raw and
               intermediate outputs, the fenced command, supervisor state and reasons, active policy).
- /transition  supervisor transitions (time, source, target, reason).
- /frame       the 108x60 RGB frame as foxglove.CompressedImage (JPEG), when frames=True.

Crash safety: messages collect in an in-memory chunk; every `flush_interval` of log time (or
`chunk_bytes` of payload) the chunk is compressed and written to the file straight away (the
stream under the mcap writer is unbuffered, so a finished chunk is in the OS the moment it is
written). A SIGKILL therefore loses at most the chunk in progress; the summary and footer that
`close()` writes are then missing, and `read_flight` reads such a file up to its last complete
chunk. (A power cut can lose what the OS had not yet written; fsync=True syncs every chunk.)

Write errors (a full disk) raise OSError from tick(); the caller decides whether flying on without
a log is acceptable.

Cost per tick: a JSON encode (tens of microseconds) and, with frames, a JPEG encode of 108x60 (about
0.1 ms); every flush a zstd compression of the chunk (about a millisecond for half a second of log).
"""

from __future__ import annotations

import base64
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from follower.daemon.jsonable import dumps, plain

TICK, TRANSITION, FRAME = "/tick", "/transition", "/frame"

_NUMBERS = {"type": "array", "items": {"type": ["number", "null"]}}
TICK_SCHEMA = {
    "title": "follower.Tick",
    "description": "One control tick; times in seconds on the daemon's clock, SI units, null = not finite",
    "type": "object",
    "properties": {
        "tick": {"type": "integer"},
        "t": {"type": "number", "description": "tick time"},
        "frame_time": {"type": ["number", "null"]},
        "frame_age": {"type": ["number", "null"]},
        "odometry_time": {"type": ["number", "null"]},
        "odometry_age": {"type": ["number", "null"]},
        "policy": {"type": "string", "description": "active policy"},
        "raw": {**_NUMBERS, "description": "policy output (ax, ay, vz, wz)"},
        "pose": {**_NUMBERS, "description": "estimated head pose (x, y, z, theta), A1/A3"},
        "command": {**_NUMBERS, "description": "fenced command sent (ax, ay, vz, wz)"},
        "state": {"type": "string"},
        "output": {"type": "string"},
        "faults": {"type": "array", "items": {"type": "string"}},
        "reason": {"type": "string"},
        "inference_ms": {"type": ["number", "null"]},
        "link": {"type": "string", "description": "vehicle link: connecting, connected, lost"},
        "vehicle_mode": {"type": ["string", "null"], "description": "the vehicle's flight mode"},
    },
    "additionalProperties": True,
}
TRANSITION_SCHEMA = {
    "title": "follower.Transition",
    "type": "object",
    "properties": {
        "time": {"type": "number"},
        "source": {"type": "string"},
        "target": {"type": "string"},
        "reason": {"type": "string"},
    },
    "additionalProperties": True,
}
# Foxglove's well-known schema, in its JSON form (bytes are base64 strings).
COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
        },
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}


class _Unbuffered:
    """The file under the mcap writer: every write goes to the OS at once (the writer writes whole
    records, so the file only ever grows by finished chunks and their indexes)."""

    def __init__(self, path: Path, fsync: bool) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
        self.position = 0
        self.fsync = fsync

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]
        self.position += len(data)
        if self.fsync:
            os.fsync(self.fd)
        return len(data)

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def flight_path(log_dir: str | Path, wall_time: float | None = None) -> Path:
    """A new file name in log_dir for a flight starting now (UTC), never an existing one."""
    d = Path(log_dir)
    d.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(time.time() if wall_time is None else wall_time))
    path, n = d / f"flight-{stamp}.mcap", 1
    while path.exists():
        n += 1
        path = d / f"flight-{stamp}-{n}.mcap"
    return path


class FlightLog:
    """See the module docstring. Times are nanoseconds (log_time_ns; e.g. time.monotonic_ns() or
    the tick time * 1e9)."""

    def __init__(self, path: str | Path, frames: bool = True, *, metadata: dict[str, str] | None = None,
                 flush_interval: float = 0.5, chunk_bytes: int = 256 * 1024, jpeg_quality: int = 90,
                 fsync: bool = False) -> None:
        self.path = Path(path)
        self.frames = frames
        self.flush_interval_ns = int(flush_interval * 1e9)
        self.chunk_bytes = chunk_bytes
        self.jpeg_quality = jpeg_quality
        self._stream = _Unbuffered(self.path, fsync)
        # The writer's own chunk limit sits above ours, so chunks end where we flush.
        self._writer = Writer(self._stream, chunk_size=4 * chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="follower")
        if metadata:
            self._writer.add_metadata("follower", {str(k): str(v) for k, v in metadata.items()})
        self._channels = {
            TICK: self._channel(TICK, TICK_SCHEMA),
            TRANSITION: self._channel(TRANSITION, TRANSITION_SCHEMA),
        }
        if frames:
            import cv2  # here, not on the first tick: the import takes a good fraction of a second

            self._cv2 = cv2
            self._channels[FRAME] = self._channel(FRAME, COMPRESSED_IMAGE_SCHEMA)
        self._sequence = dict.fromkeys(self._channels, 0)
        self._pending_bytes = 0
        self._last_flush_ns: int | None = None
        self.ticks = 0
        self.frames_skipped = 0
        self.closed = False

    def _channel(self, topic: str, schema: dict) -> int:
        schema_id = self._writer.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
        return self._writer.register_channel(topic, "json", schema_id)

    def _add(self, topic: str, data: bytes, log_time_ns: int) -> None:
        self._writer.add_message(self._channels[topic], log_time=log_time_ns, data=data,
                                 publish_time=log_time_ns, sequence=self._sequence[topic])
        self._sequence[topic] += 1
        self._pending_bytes += len(data)

    def _maybe_flush(self, log_time_ns: int) -> None:
        if self._last_flush_ns is None:
            self._last_flush_ns = log_time_ns
        if self._pending_bytes >= self.chunk_bytes or log_time_ns - self._last_flush_ns >= self.flush_interval_ns:
            self.flush()
            self._last_flush_ns = log_time_ns

    def tick(self, record: dict[str, Any], frame: np.ndarray | None, log_time_ns: int) -> None:
        """Log one tick (and its frame, if frames are on and one is given)."""
        log_time_ns = int(log_time_ns)
        self._add(TICK, dumps(record), log_time_ns)
        if self.frames and frame is not None:
            image = self._image(frame, log_time_ns)
            if image is None:
                self.frames_skipped += 1  # a corrupt frame is the supervisor's business, not a log crash
            else:
                self._add(FRAME, image, log_time_ns)
        self.ticks += 1
        self._maybe_flush(log_time_ns)

    def transition(self, record: Any, log_time_ns: int) -> None:
        """Log a supervisor transition (a follower.core.supervisor.Transition or a dict)."""
        log_time_ns = int(log_time_ns)
        self._add(TRANSITION, dumps(plain(record)), log_time_ns)
        self._maybe_flush(log_time_ns)

    def _image(self, frame: np.ndarray, log_time_ns: int) -> bytes | None:
        """The frame as a CompressedImage message, or None if it is not an RGB uint8 image."""
        cv2 = self._cv2
        if not (isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.ndim == 3
                and frame.shape[2] == 3 and frame.shape[0] > 0 and frame.shape[1] > 0):
            return None
        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(frame[..., ::-1]),
                                [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            return None
        sec, nsec = divmod(log_time_ns, 1_000_000_000)
        return dumps({
            "timestamp": {"sec": sec, "nsec": nsec},
            "frame_id": "camera",
            "data": base64.b64encode(jpeg.tobytes()).decode(),
            "format": "jpeg",
        })

    def flush(self) -> None:
        """Finish the chunk in progress and write it to the file now."""
        if not self.closed:
            self._writer.flush()
            self._pending_bytes = 0

    def close(self) -> None:
        """Write the last chunk, the indexes and the footer. Idempotent."""
        if self.closed:
            return
        try:
            self._writer.finish()
        finally:
            self._stream.close()
            self.closed = True

    def __enter__(self) -> "FlightLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- reading ------------------------------------------------------------------------------------


@dataclass
class FlightReader:
    """Iterates (topic, log_time_ns, value) over a flight log in file order: value is a dict for
    /tick and /transition, an RGB uint8 array for /frame (decode_frames=False: the record's dict).

    A file without its footer (a killed writer) is read to its last complete chunk; afterwards
    `complete` says whether the footer was reached and `stopped` why reading ended early."""

    path: str | Path
    decode_frames: bool = True
    complete: bool = False
    stopped: str | None = None

    def __post_init__(self) -> None:
        self.metadata: dict[str, dict[str, str]] = {}

    def __iter__(self) -> Iterator[tuple[str, int, Any]]:
        topics: dict[int, str] = {}
        footer = False
        with open(self.path, "rb") as f:
            # The non-seeking reader: it walks records from the start, so it needs no summary or
            # footer; validate_crcs makes a chunk cut short fail its CRC rather than yield garbage.
            records = StreamReader(f, validate_crcs=True, record_size_limit=256 * 2**20).records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    self.complete = footer  # the reader also checked the closing magic
                    break
                except Exception as exc:  # a torn last record: EndOfFile, struct/CRC/zstd errors
                    self.stopped = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                    return
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = topics.get(record.channel_id, f"#{record.channel_id}")
                    yield topic, record.log_time, self._decode(topic, record.data)
                elif isinstance(record, Footer):
                    footer = True
                elif isinstance(record, Metadata):
                    self.metadata[record.name] = dict(record.metadata)

    def _decode(self, topic: str, data: bytes) -> Any:
        value = json.loads(data)
        if topic == FRAME and self.decode_frames:
            import cv2

            jpeg = np.frombuffer(base64.b64decode(value["data"]), np.uint8)
            bgr = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
            return np.ascontiguousarray(bgr[..., ::-1])
        return value


def read_flight(path: str | Path, decode_frames: bool = True) -> Iterator[tuple[str, int, Any]]:
    """(topic, log_time_ns, dict or RGB image) for every message; tolerates a truncated file."""
    return iter(FlightReader(path, decode_frames))
