"""The flight log: one MCAP file per flight, the channels of follower.daemon.topics (JSON messages with
JSON schemas, which Foxglove shows; the live view carries the same ones).

Crash safety: messages collect in an in-memory chunk; every `flush_interval` of log time (or
`chunk_bytes` of payload) the chunk is compressed and written to the file straight away (the
stream under the mcap writer is unbuffered, so a finished chunk is in the OS the moment it is
written). A SIGKILL therefore loses at most the chunk in progress; the summary and footer that
`close()` writes are then missing, and `read_flight` reads such a file up to its last complete
chunk. (A power cut can lose what the OS had not yet written; fsync=True syncs every chunk.)

A FlightLog itself is synchronous: a write error (a full disk, EIO, a read-only remount, the file
deleted) raises OSError from write()/tick(). The daemon never calls it from the tick: it hands the
encoded messages to an Outlet (follower.daemon.outlet), whose thread writes them and which turns a
failure into one journal line, a count and a closed log, while the flight goes on.

Cost per tick: a JSON encode (tens of microseconds) and, with frames, a JPEG encode of 108x60 (about
0.1 ms); every flush a zstd compression of the chunk (about a millisecond for half a second of log).
"""

from __future__ import annotations

import errno
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from follower.daemon.topics import (ANNOTATIONS, FRAME, JPEG_QUALITY, METADATA, SCHEMAS, TICK, TRANSITION, decode,
                                    encode_tick_messages, encode_transition, schema_bytes, topics)
from follower.files import replacing

__all__ = ["ANNOTATIONS", "FRAME", "TICK", "TRANSITION", "FlightLog", "FlightReader", "flight_path",
           "log_dir_problem", "read_flight", "repair"]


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

    def check(self) -> None:
        """Raise if the file is gone (its directory removed mid-flight): writes to a deleted file
        succeed, but nothing would be left to read."""
        if os.fstat(self.fd).st_nlink == 0:
            raise OSError(errno.ENOENT, "the flight log file was deleted", None)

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


def log_dir_problem(log_dir: str | Path) -> str | None:
    """Why flight logs could not be written under log_dir (without creating it), or None."""
    d = Path(log_dir)
    probe = d
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        return f"{probe} is not a directory"
    if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
        return f"{probe} is not writable" if probe == d else f"cannot create it: {probe} is not writable"
    return None


class FlightLog:
    """See the module docstring. Times are nanoseconds (log_time_ns; e.g. time.monotonic_ns() or
    the tick time * 1e9). `open_stream(path, fsync)` makes the file object under the writer (tests
    give it one that fails like a full disk)."""

    def __init__(self, path: str | Path, frames: bool = True, *, metadata: dict[str, str] | None = None,
                 flush_interval: float = 0.5, chunk_bytes: int = 256 * 1024, jpeg_quality: int = JPEG_QUALITY,
                 fsync: bool = False, open_stream: Callable[[Path, bool], Any] | None = None) -> None:
        self.path = Path(path)
        self.frames = frames
        self.topics = topics(frames)
        self.flush_interval_ns = int(flush_interval * 1e9)
        self.chunk_bytes = chunk_bytes
        self.jpeg_quality = jpeg_quality
        self.closed = False
        if frames:
            import cv2  # noqa: F401 - here, not on the first tick: the import takes a good fraction of a second
        self._stream = (open_stream or _Unbuffered)(self.path, fsync)
        try:
            # The writer's own chunk limit sits above ours, so chunks end where we flush.
            self._writer = Writer(self._stream, chunk_size=4 * chunk_bytes, compression=CompressionType.ZSTD)
            self._writer.start(profile="", library="follower")
            if metadata:
                self._writer.add_metadata("follower", {str(k): str(v) for k, v in metadata.items()})
            self._channels = {t: self._channel(t) for t in self.topics}
        except BaseException:
            self.discard()  # a log that could not even start leaves no file behind
            raise
        self._sequence = dict.fromkeys(self._channels, 0)
        self._pending_bytes = 0
        self._last_flush_ns: int | None = None
        self.ticks = 0
        self.frames_skipped = 0

    keeps_metadata = True  # (METADATA + name, JSON object) messages become metadata records

    def add_metadata(self, name: str, values: dict) -> None:
        """One MCAP metadata record (Foxglove: the file's info): what flew, with what, on what."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    def _channel(self, topic: str) -> int:
        schema_id = self._writer.register_schema(SCHEMAS[topic]["title"], "jsonschema", schema_bytes(topic))
        return self._writer.register_channel(topic, "json", schema_id)

    def write(self, messages: list[tuple[str, bytes]], log_time_ns: int) -> None:
        """Log encoded messages (follower.daemon.topics) of one time, then flush if one is due (so a
        tick's messages share a chunk); a topic this log does not carry is ignored."""
        if self.closed:
            return
        log_time_ns = int(log_time_ns)
        for topic, data in messages:
            if topic.startswith(METADATA):
                self.add_metadata(topic.removeprefix(METADATA), json.loads(data))
                continue
            if topic not in self._channels:
                continue
            self._writer.add_message(self._channels[topic], log_time=log_time_ns, data=data,
                                     publish_time=log_time_ns, sequence=self._sequence[topic])
            self._sequence[topic] += 1
            self._pending_bytes += len(data)
            if topic == TICK:
                self.ticks += 1
        if self._last_flush_ns is None:
            self._last_flush_ns = log_time_ns
        if self._pending_bytes >= self.chunk_bytes or log_time_ns - self._last_flush_ns >= self.flush_interval_ns:
            self.flush()
            self._last_flush_ns = log_time_ns

    def tick(self, record: dict[str, Any], frame: np.ndarray | None, log_time_ns: int) -> None:
        """Encode and log one tick (and its frame and overlay, if frames are on and one is given)."""
        self.write(encode_tick_messages(record, frame if self.frames else None, log_time_ns, self.jpeg_quality,
                                        on_bad_frame=self._bad_frame), log_time_ns)

    def _bad_frame(self) -> None:
        self.frames_skipped += 1  # a corrupt frame is the supervisor's business, not a log crash

    def transition(self, record: Any, log_time_ns: int) -> None:
        """Log a supervisor transition (a follower.core.supervisor.Transition or a dict)."""
        self.write([(TRANSITION, encode_transition(record))], log_time_ns)

    def flush(self) -> None:
        """Finish the chunk in progress and write it to the file now."""
        if not self.closed:
            self._writer.flush()
            self._pending_bytes = 0
            check = getattr(self._stream, "check", None)
            if check is not None:
                check()

    def close(self) -> None:
        """Write the last chunk, the indexes and the footer. Idempotent."""
        if self.closed:
            return
        try:
            self._writer.finish()
        finally:
            self._stream.close()
            self.closed = True

    def abandon(self) -> None:
        """Close the file as it is, after a write failed: what was written reads back to its last
        complete chunk. Never raises."""
        self.closed = True
        try:
            self._stream.close()
        except Exception:  # noqa: BLE001 - closing a file on a failed disk may fail too
            pass

    def discard(self) -> None:
        """Close and remove the file (a start that failed before the first tick). Never raises."""
        self.abandon()
        try:
            if self.path.is_file():  # never a device (/dev/full) or anything else we did not create
                self.path.unlink()
        except OSError:
            pass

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
        return decode(topic, data, self.decode_frames)


def read_flight(path: str | Path, decode_frames: bool = True) -> Iterator[tuple[str, int, Any]]:
    """(topic, log_time_ns, dict or RGB image) for every message; tolerates a truncated file."""
    return iter(FlightReader(path, decode_frames))


# -- repair ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Repaired:
    messages: int
    complete: bool  # the file had its footer: nothing was lost, it is rewritten all the same
    stopped: str | None  # why reading the original ended early


def repair(path: str | Path, out: str | Path) -> Repaired:
    """Rewrite the flight log at `path` (one cut short by a crash: no summary, no footer, a torn last
    chunk) into `out`, a complete MCAP with every record read up to the last complete chunk: schemas,
    channels, messages (times and sequence numbers kept), metadata and attachments. The seeking
    readers (mcap's make_reader, Foxglove's indexed loading) need the summary and footer this writes.
    `out` is written beside itself and renamed into place, so it is never half a file."""
    path, out = Path(path), Path(out)
    complete, stopped, count, started = False, None, 0, False
    with replacing(out) as partial, open(path, "rb") as f, open(partial, "wb") as g:
        writer = Writer(g, compression=CompressionType.ZSTD)
        writer.start(profile="", library="follower (log repair)")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        records = StreamReader(f, validate_crcs=True, record_size_limit=256 * 2**20).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except Exception as exc:  # a torn last record, as FlightReader meets it
                if not started:  # not a log at all: never "repaired" into an empty one
                    raise ValueError(f"not an MCAP file ({type(exc).__name__}: {exc})") from None
                stopped = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                break
            started = True
            if isinstance(record, Schema) and record.id not in schemas:
                schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel) and record.id not in channels:
                channels[record.id] = writer.register_channel(record.topic, record.message_encoding,
                                                              schemas.get(record.schema_id, 0), dict(record.metadata))
            elif isinstance(record, Message) and record.channel_id in channels:
                writer.add_message(channels[record.channel_id], log_time=record.log_time, data=record.data,
                                   publish_time=record.publish_time, sequence=record.sequence)
                count += 1
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Attachment):
                writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
            elif isinstance(record, Footer):
                complete = True
        writer.finish()
    return Repaired(count, complete, stopped)
