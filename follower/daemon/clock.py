"""Clocks for the tick: the monotonic clock in flight, a virtual one in tests and the fast demo.

Both share one interface, `now()` in seconds and `await sleep_until(t)`, so the daemon never reads
time any other way and a test can run a minute of flight in a fraction of a second, deterministically.
"""

from __future__ import annotations

import asyncio
import time


class MonotonicClock:
    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, t: float) -> None:
        delay = t - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)


class VirtualClock:
    """Time moves only when the daemon sleeps: each sleep jumps straight to its deadline."""

    def __init__(self, start: float = 0.0):
        self._t = start

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> None:
        self._t += dt

    async def sleep_until(self, t: float) -> None:
        self._t = max(self._t, t)
        await asyncio.sleep(0)  # let the other tasks (console, status) run
