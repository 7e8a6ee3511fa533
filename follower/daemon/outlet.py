"""An outlet: where the tick's encoded messages go (the flight log, the live view) without the tick
ever waiting for it.

The tick only puts its encoded messages ([(topic, data), ...] of one log time) into a bounded
queue; the outlet's own thread hands them to its sink (anything with `topics`,
`write(messages, log_time_ns)`, `close()` and `abandon()`). When the sink cannot keep up (a slow disk), messages are dropped and counted, frames
first. When the sink fails (a full disk, EIO, a read-only file system, the file deleted), the
failure is logged once, the sink is abandoned (a flight log keeps what it wrote so far), and the
outlet stays closed; `status()` says which, for the console.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

from follower.daemon.topics import IMAGE_TOPICS, METADATA

log = logging.getLogger("follower.daemon")

BLOCK_MAX_S = 10.0  # block mode: a sink this far behind is taken for hung, and put() drops again


def describe(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror + (f": {exc.filename}" if exc.filename else "")
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


class Outlet:
    """See the module docstring. block=True: a full queue makes put() wait for room instead of
    dropping (for flights on a virtual clock, where waiting costs no flight time); it still never
    waits on a sink that has failed."""

    def __init__(self, name: str, sink, *, maxsize: int = 256, block: bool = False) -> None:
        self.name = name
        self.sink = sink
        self.topics = frozenset(sink.topics)
        self.metadata = getattr(sink, "keeps_metadata", False)  # takes (METADATA + name, record) too
        self.block = block
        self.written = 0  # messages
        self.dropped = 0  # messages not written because the sink was behind
        self.error: str | None = None  # why the sink failed
        self._queue: queue.Queue = queue.Queue(maxsize)
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"outlet {name}", daemon=True)
        self._thread.start()

    @property
    def open(self) -> bool:
        return self.error is None and not self._closing.is_set()

    def wants(self, topic: str) -> bool:
        return self.open and topic in self.topics

    def put(self, messages: list[tuple[str, bytes]], log_time_ns: int) -> bool:
        """Queue one time's messages; never raises, waits only in block mode. False: not (all) queued."""
        if not self.open:
            return False
        messages = [(topic, data) for topic, data in messages
                    if topic in self.topics or (self.metadata and topic.startswith(METADATA))]
        # Frames are the bulk of the log: drop them first, while there is room for the ticks.
        if not self.block and self._queue.qsize() >= self._queue.maxsize // 2:
            kept = [m for m in messages if m[0] not in IMAGE_TOPICS]
            self._drop(len(messages) - len(kept))
            messages = kept
        if not messages:
            return False
        item = (messages, log_time_ns)
        give_up = time.monotonic() + BLOCK_MAX_S
        while True:
            try:
                self._queue.put(item, timeout=0.1) if self.block else self._queue.put_nowait(item)
                return True
            except queue.Full:
                if (not self.block or self.error is not None or not self._thread.is_alive()
                        or time.monotonic() > give_up):
                    self._drop(len(messages))
                    return False

    def _drop(self, n: int) -> None:
        if n <= 0:
            return
        if self.dropped == 0:
            log.warning("%s cannot keep up: dropping messages (counted in the console status)", self.name)
        self.dropped += n

    def _run(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=0.05)
            except queue.Empty:
                if self._closing.is_set():
                    break
                continue
            try:
                self.sink.write(*item)
                self.written += len(item[0])
            except Exception as exc:  # noqa: BLE001 - whatever the sink raises, the flight goes on
                self._fail(exc)
                return
        try:
            self.sink.close()
        except Exception as exc:  # noqa: BLE001
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        self.error = describe(exc)
        log.error("%s failed: %s; it is closed and the flight goes on without it", self.name, self.error)
        try:
            self.sink.abandon()
        except Exception:  # noqa: BLE001
            log.exception("%s could not be abandoned cleanly", self.name)

    def stop(self) -> None:
        """Take no more messages; the thread writes what is queued and closes the sink."""
        self._closing.set()

    def close(self, timeout: float = 5.0) -> bool:
        """stop(), and wait at most `timeout` s for the sink to be closed. False if it was still
        blocked (it is left to its daemon thread) or had failed."""
        self.stop()
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.error("%s still blocked after %.0f s at shutdown: %d messages not written",
                      self.name, timeout, self._queue.qsize())
            return False
        return self.error is None

    def status(self) -> dict:
        state = "failed" if self.error is not None else "closed" if self._closing.is_set() else "writing"
        status = {"state": state, "written": self.written, "dropped": self.dropped, "queued": self._queue.qsize(),
                  "error": self.error}
        path = getattr(self.sink, "path", None) or getattr(self.sink, "url", None)
        if path is not None:
            status["where"] = str(path)
        return status
