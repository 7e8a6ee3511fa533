"""Times the garbage collector: a collection holds the interpreter, so whichever thread runs it, the
tick, the inference thread's Python parts and the decoder all wait meanwhile. The tick puts the time
spent collecting since the previous tick in its record (`gc_ms`, `gc_generation`), so a flight log
shows whether a late tick or a late inference was the collector's doing.
"""

from __future__ import annotations

import gc
import time


class CollectorTimer:
    """A gc.callbacks hook: start() it for the flight, take() once per tick, stop() at the end."""

    def __init__(self) -> None:
        self._started: float | None = None
        # (ms collecting, highest generation collected or None), replaced whole so take() reads a pair.
        self._since: tuple[float, int | None] = (0.0, None)

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._started = time.perf_counter()
        elif self._started is not None:
            ms, generation = self._since
            generation = info["generation"] if generation is None else max(generation, info["generation"])
            self._since = (ms + 1000.0 * (time.perf_counter() - self._started), generation)
            self._started = None

    def take(self) -> tuple[float, int | None]:
        """Time collecting since the last take(), ms, and the highest generation collected (None: none ran)."""
        since, self._since = self._since, (0.0, None)
        return since

    def start(self) -> None:
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)

    def stop(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)
