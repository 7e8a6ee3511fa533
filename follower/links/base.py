"""What every vehicle link shares, in one base class (as python-can's BusABC is for its CAN buses).

A link adapter (follower.links.mavlink, follower.links.bebop) derives from `LinkBase`, which keeps:

- One clock: the `clock` it is built with (the daemon's; `clock.now()` in seconds) times everything
  the link does, its dead-man included, so a test on a virtual clock drives every link the same way.
- The dead-man (`Deadman`, in the link's own thread so that a blocked event loop cannot stop it):
  when the daemon has sent nothing for `config.deadman_ms` while the adapter says its vehicle would
  fly on without us (`_deadman_may_hover`), the link sends the vehicle's hover (`_deadman_hover`) every
  HOVER_PERIOD until commands resume. The thread looks every WATCH_PERIOD (`watch(now)`, which also
  runs the adapter's own timers, `_on_watch`); its hovers are counted under DEADMAN_HOVERS and each
  time it takes over under "deadman_engaged".
- Operator actions: `vehicle(action, now)` refuses any action that is not one of
  follower.core.io.VEHICLE_ACTIONS, names why for those the vehicle lacks (UNSUPPORTED) and says
  why nothing needs doing for those it has no use for (NOTHING_TO_DO), before the adapter's `_act`.
- The counters: `counts`, the names each adapter declares in COUNTERS and the dead-man's; an
  undeclared name is a KeyError, not a new counter.
- The typed command: `send(control, now)` takes a follower.core.types.Control. The daemon's tick still
  hands the fenced command in its array form (ax, ay, vz, wz), which is converted here, once; one that
  is not a valid Control (a NaN, the wrong shape) reaches the adapter's `_send` as None, for it to
  send its safe substitute and count it in its own words.

One lock (`_lock`, re-entrant) serialises the dead-man thread with the loop; adapters take it around
whatever the thread also touches.
"""

from __future__ import annotations

import logging
import math
import threading
from abc import ABC, abstractmethod

from follower.core.io import VEHICLE_ACTIONS, LinkHealth, OdometrySample
from follower.core.types import Control

log = logging.getLogger(__name__)


class Counters:
    """Named event counts, declared up front (so a typo fails loudly instead of counting elsewhere)."""

    def __init__(self, names):
        self._counts = dict.fromkeys(names, 0)

    def add(self, name: str, n: int = 1) -> int:
        self._counts[name] += n
        return self._counts[name]

    def __getitem__(self, name: str) -> int:
        return self._counts[name]

    def as_dict(self) -> dict[str, int]:
        return dict(self._counts)


class Deadman:
    """When to hover a vehicle the daemon stopped commanding. Sans-IO: every time is passed in, on the
    link's clock. `commanded(now)` on every command that goes out (not the dead-man's own hovers);
    `step(now, may_hover)` on every look of the link's thread."""

    def __init__(self, timeout_s: float, hover_period_s: float = 0.0):
        self.timeout = timeout_s
        self.hover_period = hover_period_s  # at least this long between hovers (0: one per look)
        self.last_command = -math.inf
        self.last_hover = -math.inf
        self.engaged = False

    def commanded(self, now: float) -> None:
        self.last_command = now

    def quiet_for(self, now: float) -> float:
        """Seconds since the last command (inf before the first)."""
        return now - self.last_command

    def step(self, now: float, may_hover: bool) -> tuple[bool, bool]:
        """(a hover is due now, the dead-man has just taken over)."""
        engaged = may_hover and self.quiet_for(now) >= self.timeout
        took_over = engaged and not self.engaged
        self.engaged = engaged
        due = engaged and now - self.last_hover >= self.hover_period
        if due:
            self.last_hover = now
        return due, took_over


class LinkBase(ABC):
    """A follower.core.io.Link: see the module docstring for what it keeps; subclasses do the protocol."""

    NAME = "link"  # names the dead-man's thread and its log lines
    COUNTERS: tuple[str, ...] = ()
    WATCH_PERIOD = 0.05  # s between the dead-man thread's looks
    HOVER_PERIOD = 0.0  # s: at least this long between the dead-man's hovers (0: every look)
    DEADMAN_HOVERS = "deadman_hovers"  # the counter of the dead-man's hovers
    UNSUPPORTED: dict[str, str] = {}  # operator action -> why this vehicle has none (refused)
    NOTHING_TO_DO: dict[str, str] = {}  # operator action -> why nothing needs doing (accepted, nothing sent)

    def __init__(self, config, clock):
        """`config` has deadman_ms; `clock.now()` is the daemon's clock, in seconds."""
        self.config = config
        self.clock = clock
        self._lock = threading.RLock()
        self.counts = Counters((*self.COUNTERS, self.DEADMAN_HOVERS, "deadman_engaged"))
        self.deadman = Deadman(config.deadman_ms / 1000.0, self.HOVER_PERIOD)
        self._closing = threading.Event()
        self._watcher: threading.Thread | None = None
        self._invalid_commands = 0

    # -- the Link contract ---------------------------------------------------------------------

    @abstractmethod
    async def run(self) -> None:
        """Receive, keep the vehicle informed, reconnect, until close(); start the dead-man with
        _start_watching()."""

    @abstractmethod
    def latest(self) -> OdometrySample | None: ...

    @abstractmethod
    def health(self, now: float) -> LinkHealth: ...

    def send(self, control: Control, now: float):
        """Fly `control` (fenced, SI, yaw frame); what went out, where the adapter says (the flight log
        records it). An array (ax, ay, vz, wz) is converted here; one that is no valid Control is
        passed on as None (the adapter sends its safe substitute)."""
        if not isinstance(control, Control):
            try:
                control = Control.from_array(control)
            except (TypeError, ValueError) as exc:
                self._invalid_commands += 1
                if self._invalid_commands == 1 or self._invalid_commands % 1000 == 0:
                    log.warning("%s: a command that is no Control (%d so far): %s", self.NAME,
                                self._invalid_commands, exc)
                control = None
        return self._send(control, now)

    @abstractmethod
    def hover(self, now: float): ...

    @abstractmethod
    def land(self, now: float) -> None: ...

    def vehicle(self, action: str, now: float) -> tuple[bool, str]:
        """An operator's action: (accepted, one readable sentence). Checked here for every link."""
        if not isinstance(action, str) or action not in VEHICLE_ACTIONS:
            return False, f"unknown action {action!r}: one of {', '.join(VEHICLE_ACTIONS)}"
        if action in self.UNSUPPORTED:
            return False, self.UNSUPPORTED[action]
        if action in self.NOTHING_TO_DO:
            return True, self.NOTHING_TO_DO[action]
        return self._act(action, now)

    def close(self) -> None:
        self._closing.set()
        self._stop_watching()
        self._on_close()

    # -- for subclasses ------------------------------------------------------------------------

    @abstractmethod
    def _send(self, control: Control | None, now: float):
        """Fly `control`, or (None) the safe substitute for a command that was not a valid Control."""

    @abstractmethod
    def _act(self, action: str, now: float) -> tuple[bool, str]:
        """One of VEHICLE_ACTIONS that is in neither UNSUPPORTED nor NOTHING_TO_DO."""

    @abstractmethod
    def _deadman_may_hover(self, now: float) -> bool:
        """Whether the vehicle would fly on without our commands, so that the dead-man must hover it."""

    @abstractmethod
    def _deadman_hover(self, now: float) -> bool:
        """Send the dead-man's hover; whether one went out."""

    def _on_watch(self, now: float) -> None:
        """The adapter's own timers, on each look of the dead-man's thread (retries, pings, timeouts)."""

    def _on_close(self) -> None:
        """Release what the adapter holds (its transport)."""

    # -- the dead-man's thread -----------------------------------------------------------------

    def watch(self, now: float) -> None:
        """One look of the dead-man's thread at `now` (public so that a test on a virtual clock can
        take it): the dead-man, then the adapter's own timers."""
        with self._lock:
            due, took_over = self.deadman.step(now, self._deadman_may_hover(now))
            if due and self._deadman_hover(now):
                self.counts.add(self.DEADMAN_HOVERS)
            if took_over:
                self.counts.add("deadman_engaged")
                quiet_ms = 1000.0 * self.deadman.quiet_for(now)
                log.warning("%s dead-man: hovering (%s)", self.NAME, f"no setpoint for {quiet_ms:.0f} ms"
                            if math.isfinite(quiet_ms) else "no setpoint yet")
        self._on_watch(now)

    def _start_watching(self) -> None:
        if self._watcher is None and not self._closing.is_set():
            self._watcher = threading.Thread(target=self._watch_loop, name=f"{self.NAME}-deadman", daemon=True)
            self._watcher.start()

    def _stop_watching(self) -> None:
        thread = self._watcher
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=1.0)

    def _watch_loop(self) -> None:
        while not self._closing.wait(self.WATCH_PERIOD):
            try:
                self.watch(self.clock.now())
            except Exception:  # the safety thread must outlive any bug: log it and keep going
                log.exception("%s dead-man thread", self.NAME)
