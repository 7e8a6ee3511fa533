"""Clocks for the tick: the monotonic clock in flight, a virtual one in tests and the fast demo.

Both share one interface, so the daemon and the simulated world never read time any other way and a
test can run a minute of flight in a fraction of a second, deterministically:

- `now()`: seconds.
- `await sleep_until(t)`: for the tasks that pace the world (the tick, the simulated camera and
  vehicle). On the virtual clock, time does not move while any of them is awake: a tick waiting for
  its inference thread holds time still, so compute is free in virtual time.
- `await wait_until(t)`: for observers (a scripted operator, a test): returns once time has reached t
  and never holds time back, so an observer waiting on a socket cannot stall the world.
- `await sleep_until(t, bell)`: the same, but it returns early once `bell.ring()` is called (the
  frame-triggered tick: a new frame rings, t is the watchdog). A bell rung while nobody sleeps on it
  makes the next such sleep return at once.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import time


# The event loop wakes late: its timeout goes to epoll in whole milliseconds, rounded up, so a tick
# woke most of a millisecond after its deadline. sleep_until therefore lets the loop sleep to this
# margin before t and sleeps the rest in the thread (nanosleep), a tenth of that late (bench/wakeup.py;
# BENCHMARKS.md has the figures). The loop's other tasks wait that long (under 2 ms) once per tick.
WAKE_MARGIN_S = 0.002


class Bell:
    """Brings a sleep_until(t, bell) forward. ring() is called from the loop's thread (a thread of its
    own hands it over with loop.call_soon_threadsafe)."""

    def __init__(self):
        self.rung = False
        self._sleeper: asyncio.Future | None = None
        self._on_wake = None  # the virtual clock marks the sleeper awake here, before time can move

    def ring(self) -> None:
        self.rung = True
        sleeper, on_wake = self._sleeper, self._on_wake
        if sleeper is not None and not sleeper.done():
            if on_wake is not None:
                on_wake()
            sleeper.set_result(None)

    def take(self) -> bool:
        """Whether it rang since the last take()."""
        rung, self.rung = self.rung, False
        return rung

    def _arm(self, sleeper: asyncio.Future, on_wake=None) -> None:
        self._sleeper, self._on_wake = sleeper, on_wake

    def _disarm(self) -> None:
        self._sleeper = self._on_wake = None


class MonotonicClock:
    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, t: float, bell: Bell | None = None) -> None:
        if bell is not None:
            await self._sleep_or_ring(t, bell)
            return
        early = t - WAKE_MARGIN_S - time.monotonic()
        if early > 0.0:
            await asyncio.sleep(early)
        else:
            await asyncio.sleep(0)  # still a chance for the loop's other tasks
        rest = t - time.monotonic()
        if rest > 0.0:
            time.sleep(rest)

    async def wait_until(self, t: float) -> None:
        await self.sleep_until(t)

    @staticmethod
    async def _sleep_or_ring(t: float, bell: Bell) -> None:
        if bell.rung:
            await asyncio.sleep(0)
            return
        loop = asyncio.get_running_loop()
        sleeper = loop.create_future()
        bell._arm(sleeper)
        timer = loop.call_later(max(0.0, t - WAKE_MARGIN_S - time.monotonic()),
                                lambda: sleeper.done() or sleeper.set_result(None))
        try:
            await sleeper
        finally:
            timer.cancel()
            bell._disarm()
        rest = t - time.monotonic()
        if not bell.rung and rest > 0.0:
            time.sleep(rest)


class VirtualClock:
    """Discrete-event time: when every pacing task sleeps, time jumps to the earliest wake-up.

    A task becomes a pacing task by calling sleep_until; it stops being one when it ends. Wake-ups at
    the same time run in the order they were asked for.
    """

    def __init__(self, start: float = 0.0):
        self._t = start
        self._wakeups: list[tuple[float, int, asyncio.Future]] = []  # heap: (time, order, future)
        self._order = itertools.count()
        self._pacers: set[asyncio.Task] = set()
        self._asleep: set[asyncio.Task] = set()
        self._driver: asyncio.Task | None = None
        self._changed: asyncio.Event | None = None

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> None:
        self._t += dt

    async def sleep_until(self, t: float, bell: Bell | None = None) -> None:
        task = asyncio.current_task()
        if task not in self._pacers:
            self._pacers.add(task)
            task.add_done_callback(self._leave)
        if bell is not None and bell.rung:
            await asyncio.sleep(0)
            return
        self._asleep.add(task)
        sleeper = self._wake_at(t)
        if bell is not None:
            # Awake from the ring on, synchronously: the driver must not move time before this task ran.
            bell._arm(sleeper, lambda: self._asleep.discard(task))
        try:
            await sleeper
        finally:
            self._asleep.discard(task)
            if bell is not None:
                bell._disarm()

    async def wait_until(self, t: float) -> None:
        await self._wake_at(t)

    def _wake_at(self, t: float) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        heapq.heappush(self._wakeups, (max(t, self._t), next(self._order), future))
        if self._changed is None:
            self._changed = asyncio.Event()
        self._changed.set()
        if self._driver is None or self._driver.done():
            self._driver = loop.create_task(self._drive())
        return future

    def _leave(self, task: asyncio.Task) -> None:
        self._pacers.discard(task)
        self._asleep.discard(task)
        if self._changed is not None:
            self._changed.set()

    def _all_asleep(self) -> bool:
        return self._asleep >= self._pacers

    async def _drive(self) -> None:
        while self._wakeups:
            # Let whatever is ready run first (a woken task, a reply on a socket), then check that no
            # pacing task is still awake before time moves.
            await asyncio.sleep(0)
            if not self._all_asleep():
                self._changed.clear()
                await self._changed.wait()
                continue
            t, _, future = heapq.heappop(self._wakeups)
            if future.done():  # its sleeper was cancelled
                continue
            self._t = max(self._t, t)
            future.set_result(None)
