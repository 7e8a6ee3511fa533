"""The supervisor: a pure state machine that decides, every tick, what may reach the vehicle.

No IO and no clock of its own: every call takes `now` (seconds, the same clock as the input times,
e.g. time.monotonic()), so tests drive it with plain numbers.

States and what the caller sends in each (`Decision.output`):

- PASSIVE  (start)  nothing at all: the vehicle is not ours until an operator engages.
- ENGAGED           the policy's command (after the fence), but only on a tick with no fault.
- HOLD              hover: zero tilt, zero climb, zero yaw rate.
- LANDING           a landing (the link adapter's land); ends in PASSIVE when the link reports landed.

Operator requests (`request`): engage, hold, land, release.

- engage   PASSIVE/HOLD -> ENGAGED. Refused while any fault is present, before the first tick, and
           while LANDING (hold first). If the last fault cleared less than `holdoff_ms` ago it goes
           to HOLD and becomes ENGAGED once the hold-off has passed.
- hold     PASSIVE/ENGAGED/LANDING -> HOLD, and cancels any automatic return to ENGAGED.
- land     ENGAGED/HOLD -> LANDING. Refused in PASSIVE (the vehicle is not under our control).
- release  HOLD -> PASSIVE: stop sending anything (a pilot takes over). Only from HOLD, so that the
           last thing sent is a hover.

Faults (checked every tick): frame or odometry missing, older than its limit, non-finite or from
the future; odometry physically implausible (the link's verdict, follower.core.plausibility); black or
corrupt frame; non-finite or late policy output; outside the fence margin; the vehicle link lost; the
vehicle not accepting our commands (not in our mode, disarmed, on the ground); the vehicle's own
link-loss failsafe would not hold it where it is (it would land, fall or fly on), so engaging is refused
and an engaged flight holds (a hover that keeps our link alive).
Any fault in ENGAGED forces HOLD with the fault as the reason. A fault that has stayed gone for the
hold-off returns HOLD to ENGAGED on its own. Serious faults (outside the fence margin, a policy that
gave non-finite output `nan_latch_count` times within `nan_window_s`) latch: the supervisor stays
in HOLD until an operator engages again. Faults do not move PASSIVE (it sends nothing anyway) nor
LANDING (a landing is not aborted by a stale frame).

The vehicle not accepting our commands while ENGAGED or HOLD (a pilot switched the flight mode away
from ours, or the vehicle disarmed) ends our control: back to PASSIVE with the vehicle's reason, at
once. The daemon never asks for the mode back; an operator engages again once the vehicle accepts
commands (after putting it back in our mode themselves).

Every state change is a Transition with its reason; `step()` returns those made since the previous
step, including the ones made by `request()`, so the caller logs them in one place.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum
from typing import NamedTuple

import numpy as np

from follower.core.types import IMAGE_SHAPE


class State(StrEnum):
    PASSIVE = "passive"
    ENGAGED = "engaged"
    HOLD = "hold"
    LANDING = "landing"


class Output(StrEnum):
    """What the caller sends to the vehicle this tick."""

    NOTHING = "nothing"  # PASSIVE: no command at all
    POLICY = "policy"  # the policy's (fenced) command
    HOVER = "hover"
    LAND = "land"


class Fault(StrEnum):
    FRAME_MISSING = "frame_missing"
    FRAME_STALE = "frame_stale"
    FRAME_BLACK = "frame_black"
    FRAME_CORRUPT = "frame_corrupt"
    ODOMETRY_MISSING = "odometry_missing"
    ODOMETRY_STALE = "odometry_stale"
    ODOMETRY_IMPLAUSIBLE = "odometry_implausible"
    OUTPUT_NONFINITE = "output_nonfinite"
    OUTPUT_LATE = "output_late"
    OUTSIDE_MARGIN = "outside_margin"
    LINK_LOST = "link_lost"
    VEHICLE_REFUSES = "vehicle_refuses"
    LINK_LOSS_HAZARD = "link_loss_hazard"


# Faults that need an operator engage after they clear (the fence's margin means something already
# went wrong; a policy that keeps producing NaN is broken, not glitching).
SERIOUS = frozenset({Fault.OUTSIDE_MARGIN})

REQUESTS = ("engage", "hold", "land", "release")

# An input time ahead of `now` by more than this is a clock mix-up, not a fresh input.
FUTURE_TOLERANCE_S = 0.005


@dataclass(frozen=True, slots=True)
class TickInputs:
    """What the tick knows about its inputs. Times are on the same clock as `now`; None = never received."""

    frame_time: float | None
    odometry_time: float | None
    odometry_implausible: str | None = None  # why the odometry cannot be true; None when it can
    frame_black: bool = False
    frame_corrupt: bool = False
    output_finite: bool = True  # True when the policy was not run
    output_late: bool = False
    outside_margin: bool = False
    landed: bool = False  # the link reports the vehicle on the ground (ends LANDING)
    link_lost: str | None = None  # why the vehicle link is not connected; None when it is
    vehicle_refuses: str | None = None  # why the vehicle does not accept our commands; None when it does
    link_loss_hazard: str | None = None  # what the vehicle would do if our link died, where it would not hold


@dataclass(frozen=True, slots=True)
class Transition:
    time: float
    source: State
    target: State
    reason: str


@dataclass(frozen=True, slots=True)
class Decision:
    state: State
    output: Output
    faults: tuple[str, ...]  # Fault values present this tick
    reason: str  # why the supervisor is in `state`
    transitions: list[Transition] = field(default_factory=list)
    latched: bool = False  # a serious fault needs an operator engage
    resume_in: float | None = None  # seconds of hold-off left before HOLD returns to ENGAGED

    @property
    def fly(self) -> bool:
        """Whether the policy's command may be sent this tick."""
        return self.output is Output.POLICY


class Reply(NamedTuple):
    ok: bool
    message: str


_OUTPUTS = {
    State.PASSIVE: Output.NOTHING,
    State.ENGAGED: Output.POLICY,
    State.HOLD: Output.HOVER,
    State.LANDING: Output.LAND,
}


class Supervisor:
    """See the module docstring. `config` is a follower.config.SupervisorSection (or anything with
    frame_max_age_ms, odometry_max_age_ms, holdoff_ms)."""

    def __init__(self, config, *, nan_latch_count: int = 3, nan_window_s: float = 10.0) -> None:
        self.frame_max_age = config.frame_max_age_ms / 1000.0
        self.odometry_max_age = config.odometry_max_age_ms / 1000.0
        self.holdoff = config.holdoff_ms / 1000.0
        self.nan_latch_count = nan_latch_count
        self.nan_window_s = nan_window_s
        self.state = State.PASSIVE
        self.reason = "start"
        self.faults: tuple[str, ...] = ()
        self.fault_details: tuple[str, ...] = ()
        self.latched = False
        self._auto_resume = False  # operator wants ENGAGED; HOLD is only waiting for faults to clear
        self._stepped = False
        self._clear_since: float | None = None  # first tick of the current fault-free run
        self._nonfinite: deque[float] = deque()
        self._pending: list[Transition] = []

    # -- faults -------------------------------------------------------------------------------

    def _check_time(self, now: float, t: float | None, max_age: float, what: str,
                    missing: Fault, stale: Fault, out: list[tuple[Fault, str]]) -> None:
        if t is None:
            out.append((missing, f"no {what} yet"))
            return
        age = now - t
        # NaN compares false with everything: test finiteness first or a NaN time would pass.
        if not math.isfinite(age):
            out.append((stale, f"{what} time is not finite ({t!r})"))
        elif age > max_age:
            out.append((stale, f"{what} {age * 1000:.0f} ms old (limit {max_age * 1000:.0f} ms)"))
        elif age < -FUTURE_TOLERANCE_S:
            out.append((stale, f"{what} time {-age * 1000:.0f} ms ahead of the clock"))

    def _faults(self, now: float, inputs: TickInputs) -> list[tuple[Fault, str]]:
        found: list[tuple[Fault, str]] = []
        self._check_time(now, inputs.frame_time, self.frame_max_age, "frame",
                         Fault.FRAME_MISSING, Fault.FRAME_STALE, found)
        self._check_time(now, inputs.odometry_time, self.odometry_max_age, "odometry",
                         Fault.ODOMETRY_MISSING, Fault.ODOMETRY_STALE, found)
        if inputs.odometry_implausible is not None:
            found.append((Fault.ODOMETRY_IMPLAUSIBLE, inputs.odometry_implausible))
        if inputs.frame_black:
            found.append((Fault.FRAME_BLACK, "frame is black"))
        if inputs.frame_corrupt:
            found.append((Fault.FRAME_CORRUPT, "frame is corrupt"))
        if not inputs.output_finite:
            found.append((Fault.OUTPUT_NONFINITE, "policy output is not finite"))
        if inputs.output_late:
            found.append((Fault.OUTPUT_LATE, "policy output missed its deadline"))
        if inputs.outside_margin:
            found.append((Fault.OUTSIDE_MARGIN, "outside the fence margin"))
        if inputs.link_lost is not None:
            found.append((Fault.LINK_LOST, inputs.link_lost))
        if inputs.vehicle_refuses is not None:
            found.append((Fault.VEHICLE_REFUSES, inputs.vehicle_refuses))
        if inputs.link_loss_hazard is not None:
            found.append((Fault.LINK_LOSS_HAZARD, inputs.link_loss_hazard))
        return found

    def _repeated_nonfinite(self, now: float, nonfinite: bool) -> bool:
        if nonfinite:
            self._nonfinite.append(now)
        while self._nonfinite and now - self._nonfinite[0] > self.nan_window_s:
            self._nonfinite.popleft()
        return len(self._nonfinite) >= self.nan_latch_count

    # -- transitions --------------------------------------------------------------------------

    def _go(self, now: float, target: State, reason: str) -> None:
        if target is not self.state:
            self._pending.append(Transition(now, self.state, target, reason))
        self.state = target
        self.reason = reason

    def _held_off(self, now: float) -> bool:
        return not self.faults and self._clear_since is not None and now - self._clear_since >= self.holdoff

    def step(self, now: float, inputs: TickInputs) -> Decision:
        found = self._faults(now, inputs)
        self.faults = tuple(f.value for f, _ in found)
        self.fault_details = tuple(d for _, d in found)
        self._stepped = True
        if found:
            self._clear_since = None
        elif self._clear_since is None:
            self._clear_since = now

        serious = [d for f, d in found if f in SERIOUS]
        if self._repeated_nonfinite(now, not inputs.output_finite):
            serious.append(f"policy output not finite {len(self._nonfinite)} times "
                           f"within {self.nan_window_s:g} s")

        if self.state is State.LANDING:
            if inputs.landed:
                self._go(now, State.PASSIVE, "landed")
        elif self.state in (State.ENGAGED, State.HOLD):
            if inputs.vehicle_refuses is not None and inputs.link_lost is None:
                # A pilot took the vehicle (or it disarmed): our control ends here, for good.
                self._auto_resume = False
                self.latched = False
                self._go(now, State.PASSIVE, f"vehicle stopped accepting commands: {inputs.vehicle_refuses}")
            elif serious and not self.latched:
                self.latched = True
                self._auto_resume = False
                self._go(now, State.HOLD, f"{'; '.join(serious)}: needs an operator engage")
            elif found and self.state is State.ENGAGED:
                self._go(now, State.HOLD, "; ".join(self.fault_details))
            elif found and self._auto_resume:
                self.reason = "; ".join(self.fault_details)  # HOLD waiting: say what it waits for
            elif self.state is State.HOLD and self._auto_resume and self._held_off(now):
                self._go(now, State.ENGAGED, f"faults clear for {self.holdoff * 1000:.0f} ms")

        resume_in = None
        if self.state is State.HOLD and self._auto_resume and not self.faults and self._clear_since is not None:
            resume_in = max(0.0, self.holdoff - (now - self._clear_since))
        transitions, self._pending = self._pending, []
        return Decision(self.state, _OUTPUTS[self.state], self.faults, self.reason, transitions,
                        self.latched, resume_in)

    # -- operator -----------------------------------------------------------------------------

    def request(self, now: float, command: str) -> Reply:
        """An operator request; refused ones change nothing and say why."""
        s = self.state
        if command == "engage":
            if s is State.ENGAGED:
                return Reply(True, "already engaged")
            if s is State.LANDING:
                return Reply(False, "landing: send hold first to abort the landing")
            if not self._stepped:
                return Reply(False, "no inputs yet")
            if self.faults:
                return Reply(False, "cannot engage: " + "; ".join(self.fault_details))
            self.latched = False
            self._auto_resume = True
            self._nonfinite.clear()  # the operator has seen the NaN latch; count afresh
            if self._held_off(now):
                self._go(now, State.ENGAGED, "operator engage")
                return Reply(True, "engaged")
            wait = self.holdoff - (now - self._clear_since)
            self._go(now, State.HOLD, "operator engage: waiting for the hold-off")
            return Reply(True, f"engaging after {wait * 1000:.0f} ms of hold-off")
        if command == "hold":
            self._auto_resume = False
            if s is State.HOLD:
                self.reason = "operator hold"
                return Reply(True, "holding")
            self._go(now, State.HOLD, "operator hold")
            return Reply(True, "holding")
        if command == "land":
            if s is State.PASSIVE:
                return Reply(False, "passive: the vehicle is not under our control")
            if s is State.LANDING:
                return Reply(True, "already landing")
            self._auto_resume = False
            self._go(now, State.LANDING, "operator land")
            return Reply(True, "landing")
        if command == "release":
            if s is State.PASSIVE:
                return Reply(True, "already passive")
            if s is not State.HOLD:
                return Reply(False, f"{s.value}: hold first, then release")
            self._auto_resume = False
            self.latched = False
            self._go(now, State.PASSIVE, "operator release")
            return Reply(True, "passive")
        return Reply(False, f"unknown request {command!r}; one of {', '.join(REQUESTS)}")


# A picture has structure: neighbouring pixels differ far less than pixels differ from the frame's mean
# (rendered frames: at most 0.25; white noise: about 1.4). Above this, the frame is noise.
FLAT_STD = 3.0  # grey levels: a frame whose pixels spread less than this is one flat colour
NOISE_ROUGHNESS = 0.8


def _roughness(channel: np.ndarray) -> float:
    """Mean |difference of horizontal neighbours| over mean |deviation from the mean|, of one channel."""
    g = channel.astype(np.int16)
    step = int(np.abs(g[:, 1:] - g[:, :-1]).sum()) / (g.shape[0] * (g.shape[1] - 1))
    spread = float(np.abs(g - g.mean()).mean())
    return step / spread if spread else 0.0


class FrameVerdict(NamedTuple):
    black: bool
    corrupt: bool
    reason: str | None  # None when the frame is fine


def judge_frame(frame, black_level: float, shape: tuple[int, ...] = IMAGE_SHAPE, *,
                fault: str | None = None) -> FrameVerdict:
    """Is a preprocessed frame usable? Black: mean level below `black_level`. Corrupt: what its source
    found wrong (`fault`, follower.core.io.Frame.fault: a picture of the wrong size); not a uint8
    array of `shape` (a float array could hold NaN); one flat colour (a decoder that lost the stream
    fills grey or green); or no picture at all, only noise (a decoder fed garbage). Tens of
    microseconds on 60x108x3."""
    if fault is not None:
        return FrameVerdict(False, True, fault)
    if not isinstance(frame, np.ndarray):
        return FrameVerdict(False, True, f"frame is a {type(frame).__name__}, not an array")
    if frame.dtype != np.uint8:
        return FrameVerdict(False, True, f"frame dtype {frame.dtype}, expected uint8")
    if frame.shape != tuple(shape):
        return FrameVerdict(False, True, f"frame shape {frame.shape}, expected {tuple(shape)}")
    # Integer sum: exact and cheaper than mean(); 60*108*3*255 fits easily in uint32.
    total = int(frame.sum(dtype=np.uint64))
    mean = total / frame.size
    if mean < black_level:
        return FrameVerdict(True, False, f"frame mean level {mean:.1f} below {black_level:g}")
    # One flat colour, give or take compression noise: a grey or green picture that went through an
    # encoder decodes only nearly flat until the next key frame (up to a second), and no scene the
    # policy can fly from is this uniform.
    spread = float(frame[::2, ::2].reshape(-1, 3).std(axis=0).max())  # per channel: green is flat too
    if spread < FLAT_STD:
        return FrameVerdict(False, True, f"frame is one flat colour (level spread {spread:.1f}, about "
                                         f"{tuple(int(v) for v in frame[0, 0])})")
    ratio = _roughness(frame[::2, :, 1])  # every other row of one channel is plenty
    if ratio > NOISE_ROUGHNESS:
        return FrameVerdict(False, True, f"frame is noise, not a picture (roughness {ratio:.2f})")
    return FrameVerdict(False, False, None)
