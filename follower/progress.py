"""Progress lines of the commands that run for a while (demo, closed-loop flights, the simulated
vehicle): one line on stderr now and then, through the logger "follower.progress", so that `follower -q`
silences them and a log file or journal gets lines rather than a redrawn bar."""

from __future__ import annotations

import logging
import time

log = logging.getLogger("follower.progress")


class Heartbeat:
    """`beat(text)` says "WHAT: text" if `every` seconds of wall time have passed since the last line
    (the first call waits `every` too: a command done sooner says nothing)."""

    def __init__(self, what: str, every: float = 5.0, clock=time.monotonic):
        self.what, self.every, self.clock = what, every, clock
        self._last = clock()

    def beat(self, text: str) -> bool:
        now = self.clock()
        if now - self._last < self.every:
            return False
        self._last = now
        log.info("%s: %s", self.what, text)
        return True


def say(text: str) -> None:
    """A progress line now (where a command listens, what it wrote)."""
    log.info("%s", text)
