"""The supervisor: a pure state machine that decides, every tick, what may reach the vehicle.

No IO and no clock of its own: every call takes `now` (seconds, the same clock as the input times,
e.g. time.monotonic()), so tests drive it with plain numbers. It takes every decision of the tick: the
daemon (follower.daemon.runtime) reads the inputs, runs the policy when told to and sends what the
supervisor says, nothing more. A tick asks it three times:

1. `observe(now, frame, sample)`: before the policy runs. The frame's verdict (`judge_frame`: black,
   corrupt, and why), the fence margin, whether the policy runs this tick (in ENGAGED and HOLD, on
   usable inputs) and whether it first forgets what it remembers from an earlier flight (the first
   tick of a flight: engaged afresh).
2. `step(now, inputs)`: after it ran. The faults, the state, and what goes out (`Decision.output`).
3. `command(decision, control, odometry)`: the command itself, through the fence (follower.core.fence),
   and why it is what it is (`CommandSource`: the policy's, limited by the fence, the fence's hover,
   the supervisor's hold ...).

States and what the caller sends in each (`Decision.output`):

- PASSIVE  (start)  nothing at all: the vehicle is not ours until an operator engages.
- ENGAGED           the policy's command (after the fence), but only on a tick with no fault.
- HOLD              hover: zero tilt, zero climb, zero yaw rate.
- LANDING           a landing (the link adapter's land, asked once on entering); ends in PASSIVE when
                    the link reports landed.

Every change of state is an `Event` in a state, looked up in one table, `TRANSITIONS` ((state, event)
-> next state); the pairs it lacks are in `REFUSED`, with the reason, and change nothing. Every pair
is in exactly one of them (checked when this module is imported). Events are the operator's requests
(`Request`) and what a step finds:

- engage   PASSIVE/HOLD -> ENGAGED. Refused while any fault is present, before the first tick, and
           while LANDING (hold first). If the last fault cleared less than `holdoff_ms` ago it goes
           to HOLD (event engage_waiting) and becomes ENGAGED once the hold-off has passed (clear).
- hold     PASSIVE/ENGAGED/LANDING -> HOLD, and cancels any automatic return to ENGAGED.
- land     ENGAGED/HOLD -> LANDING. In PASSIVE too, where the vehicle is airborne (as the link last
           said): the vehicle is not ours to fly, but it is asked to land itself. Refused in PASSIVE
           on the ground (nothing to land).
- release  HOLD -> PASSIVE: stop sending anything (a pilot takes over). Only from HOLD, so that the
           last thing sent is a hover.

Faults (`Fault`, checked every tick): frame or odometry missing, older than its limit, non-finite or from
the future; odometry physically implausible (the link's verdict, follower.core.plausibility); black or
corrupt frame (with the verdict's reason); non-finite or late policy output; outside the fence margin;
the vehicle link lost; the vehicle not accepting our commands (not in our mode, disarmed, on the
ground); the vehicle's own link-loss failsafe would not hold it where it is (it would land, fall or
fly on), so engaging is refused and an engaged flight holds (a hover that keeps our link alive).
Any fault in ENGAGED forces HOLD with the fault as the reason (fault). A fault that has stayed gone for
the hold-off returns HOLD to ENGAGED on its own (clear). Serious faults (outside the fence margin, a
policy that gave non-finite output `nan_latch_count` times within `nan_window_s`) latch (latch): the
supervisor stays in HOLD until an operator engages again. Faults do not move PASSIVE (it sends nothing
anyway) nor LANDING (a landing is not aborted by a stale frame).

The vehicle not accepting our commands while ENGAGED or HOLD (a pilot switched the flight mode away
from ours, or the vehicle disarmed) ends our control (vehicle_taken): back to PASSIVE with the
vehicle's reason, at once. The daemon never asks for the mode back; an operator engages again once
the vehicle accepts commands (after putting it back in our mode themselves).

Every state change is a Transition with its event and reason; `step()` returns those made since the
previous step, including the ones made by `request()`, so the caller logs them in one place.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum
from typing import NamedTuple

import numpy as np

from follower.core import fence as fence_law
from follower.core.io import Connection, Frame, LinkHealth, OdometrySample
from follower.core.types import HOVER, IMAGE_SHAPE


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


class Request(StrEnum):
    """What an operator may ask of the supervisor (the console's words)."""

    ENGAGE = "engage"
    HOLD = "hold"
    LAND = "land"
    RELEASE = "release"


class Event(StrEnum):
    """What may move the supervisor: an operator's request, or what a step finds."""

    ENGAGE = "engage"  # an operator's engage, the inputs clean for the hold-off
    ENGAGE_WAITING = "engage_waiting"  # an operator's engage within the hold-off: hover until it has passed
    HOLD = "hold"
    LAND = "land"
    RELEASE = "release"
    LANDED = "landed"  # the link reports the vehicle on the ground
    VEHICLE_TAKEN = "vehicle_taken"  # the vehicle stopped accepting our commands (a pilot, a disarm)
    LATCH = "latch"  # a serious fault: hold until an operator engages
    FAULT = "fault"  # any fault
    CLEAR = "clear"  # no fault for the hold-off, while an operator's engage waits


P, E, H, L = State.PASSIVE, State.ENGAGED, State.HOLD, State.LANDING

# (state, event) -> the next state. A pair that leads back to its own state changes no state (no
# Transition) but may change the reason (a HOLD that waits says what for).
TRANSITIONS: dict[tuple[State, Event], State] = {
    (P, Event.ENGAGE): E, (P, Event.ENGAGE_WAITING): H, (P, Event.HOLD): H, (P, Event.LAND): L,
    (P, Event.RELEASE): P,
    (E, Event.ENGAGE): E, (E, Event.HOLD): H, (E, Event.LAND): L, (E, Event.VEHICLE_TAKEN): P,
    (E, Event.LATCH): H, (E, Event.FAULT): H,
    (H, Event.ENGAGE): E, (H, Event.ENGAGE_WAITING): H, (H, Event.HOLD): H, (H, Event.LAND): L,
    (H, Event.RELEASE): P, (H, Event.VEHICLE_TAKEN): P, (H, Event.LATCH): H, (H, Event.FAULT): H,
    (H, Event.CLEAR): E,
    (L, Event.HOLD): H, (L, Event.LAND): L, (L, Event.LANDED): P,
}
# The pairs TRANSITIONS lacks, and why: a refused request is answered with this; a refused event of a
# step changes nothing.
_FAULTS_IN_PASSIVE = "passive: faults do not move it (it sends nothing)"
_NOT_LANDING = "not landing: the vehicle's landed report changes nothing"
_ABORT_FIRST = "landing: send hold first to abort the landing"
_LANDING_GOES_ON = "landing: a landing is not aborted by a fault"
REFUSED: dict[tuple[State, Event], str] = {
    (P, Event.LANDED): "passive: no landing to end",
    (P, Event.VEHICLE_TAKEN): "already passive",
    (P, Event.LATCH): _FAULTS_IN_PASSIVE, (P, Event.FAULT): _FAULTS_IN_PASSIVE,
    (P, Event.CLEAR): "passive: no engage waits for the hold-off",
    (E, Event.ENGAGE_WAITING): "already engaged",
    (E, Event.RELEASE): "engaged: hold first, then release",
    (E, Event.LANDED): _NOT_LANDING,
    (E, Event.CLEAR): "already engaged",
    (H, Event.LANDED): _NOT_LANDING,
    (L, Event.ENGAGE): _ABORT_FIRST, (L, Event.ENGAGE_WAITING): _ABORT_FIRST,
    (L, Event.RELEASE): "landing: hold first, then release",
    (L, Event.VEHICLE_TAKEN): "landing: a vehicle that refuses our commands may be landing in its own mode",
    (L, Event.LATCH): _LANDING_GOES_ON, (L, Event.FAULT): _LANDING_GOES_ON,
    (L, Event.CLEAR): "landing: no engage waits for the hold-off",
}
del P, E, H, L


def check_table(transitions=TRANSITIONS, refused=REFUSED) -> None:
    """Every (state, event) pair is either defined or refused, never both and never neither."""
    pairs = set(itertools.product(State, Event))
    both = set(transitions) & set(refused)
    neither = pairs - set(transitions) - set(refused)
    unknown = (set(transitions) | set(refused)) - pairs
    if both or neither or unknown:
        raise AssertionError(f"supervisor table: both defined and refused {sorted(both)}; neither {sorted(neither)}; "
                             f"not a (state, event) {sorted(unknown)}")


check_table()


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

REQUESTS = tuple(r.value for r in Request)

# An input time ahead of `now` by more than this is a clock mix-up, not a fresh input.
FUTURE_TOLERANCE_S = 0.005

# States in which the policy runs (in HOLD too, so that its faults are seen before it flies again).
FLYING = (State.ENGAGED, State.HOLD)


class SupervisorError(Exception):
    """The supervisor was made to fire an event its table refuses: a bug in this module."""


@dataclass(frozen=True, slots=True)
class TickInputs:
    """What the tick knows about its inputs. Times are on the same clock as `now`; None = never received."""

    frame_time: float | None
    odometry_time: float | None
    odometry_implausible: str | None = None  # why the odometry cannot be true; None when it can
    frame_black: bool = False
    frame_corrupt: bool = False
    frame_reason: str | None = None  # why the frame is black or corrupt (FrameVerdict.reason)
    output_finite: bool = True  # True when the policy was not run
    output_late: bool = False
    outside_margin: bool = False
    landed: bool = False  # the link reports the vehicle on the ground (ends LANDING)
    airborne: bool = False  # the link reports the vehicle in the air (a land in PASSIVE asks it to land)
    link_lost: str | None = None  # why the vehicle link is not connected; None when it is
    vehicle_refuses: str | None = None  # why the vehicle does not accept our commands; None when it does
    link_loss_hazard: str | None = None  # what the vehicle would do if our link died, where it would not hold


@dataclass(frozen=True, slots=True)
class Transition:
    time: float
    source: State
    target: State
    reason: str
    event: Event | None = None  # what made it


@dataclass(frozen=True, slots=True)
class Decision:
    state: State
    output: Output
    faults: tuple[Fault, ...]  # the faults present this tick
    reason: str  # why the supervisor is in `state`
    transitions: list[Transition] = field(default_factory=list)
    latched: bool = False  # a serious fault needs an operator engage
    resume_in: float | None = None  # seconds of hold-off left before HOLD returns to ENGAGED
    frame_reason: str | None = None  # why this tick's frame is black or corrupt; None when it is fine

    @property
    def fly(self) -> bool:
        """Whether the policy's command may be sent this tick."""
        return self.output is Output.POLICY

    @property
    def land(self) -> bool:
        """Whether the vehicle is asked to land this tick: once, on entering LANDING (asking again would
        fight a pilot who takes over during the landing)."""
        return any(tr.target is State.LANDING for tr in self.transitions)


class Reply(NamedTuple):
    ok: bool
    message: str


_OUTPUTS = {
    State.PASSIVE: Output.NOTHING,
    State.ENGAGED: Output.POLICY,
    State.HOLD: Output.HOVER,
    State.LANDING: Output.LAND,
}


class CommandSource(StrEnum):
    """Why the command of a tick is what it is (the flight log's `command_source`)."""

    NOTHING = "nothing"  # PASSIVE: nothing sent
    LAND = "land"  # LANDING: the vehicle lands itself
    POLICY = "policy"  # the policy's command, inside the fence as it was
    FENCE_LIMIT = "fence_limit"  # the policy's command, limited by the fence
    FENCE_HOVER = "fence_hover"  # the fence's hover in place of the policy's command (see `Command.fence`)
    HOLD = "hold"  # the supervisor holds: the vehicle's hover
    NO_OUTPUT = "no_output"  # ENGAGED, but the policy gave nothing this tick: the vehicle's hover


@dataclass(frozen=True, slots=True)
class Command:
    """What the caller sends this tick: `values` (ax, ay, vz, wz) with the link's send(), or the link's
    hover() where `hover`, or nothing (values None); the land request where `land`."""

    source: CommandSource
    values: np.ndarray | None = None
    land: bool = False
    fence: str | None = None  # why the fence hovered (outside the margin, the velocity unknown ...)

    @property
    def hover(self) -> bool:
        return self.source in (CommandSource.HOLD, CommandSource.NO_OUTPUT)


@dataclass(frozen=True, slots=True)
class Observation:
    """What the supervisor makes of a tick's inputs before the policy runs (`Supervisor.observe`)."""

    frame_time: float | None
    odometry_time: float | None
    verdict: "FrameVerdict | None"  # None: no frame
    implausible: str | None  # the link's verdict on the odometry
    outside_margin: bool
    landed: bool
    run_policy: bool  # the policy steps this tick
    forget: bool  # ...and first forgets what it remembers of an earlier flight

    def inputs(self, *, output_finite: bool = True, output_late: bool = False,
               link: LinkHealth | None = None) -> TickInputs:
        """The step's inputs: these, what the policy gave, and the link's health (taken after the
        policy's step: the link went on receiving meanwhile)."""
        v = self.verdict
        return TickInputs(
            frame_time=self.frame_time, odometry_time=self.odometry_time, odometry_implausible=self.implausible,
            frame_black=bool(v and v.black), frame_corrupt=bool(v and v.corrupt), frame_reason=v.reason if v else None,
            output_finite=output_finite, output_late=output_late, outside_margin=self.outside_margin,
            landed=self.landed, airborne=bool(link and link.airborne), **(link_faults(link) if link else {}))


def link_faults(health: LinkHealth) -> dict:
    """The supervisor's view of the link: lost (not connected), connected but refusing commands, or
    accepting them from a vehicle that would not hold where it is if our link died."""
    if health.connection is not Connection.CONNECTED:
        return {"link_lost": f"vehicle link {health.connection.value}" + (f": {health.reason}" if health.reason else "")}
    if not health.accepts_commands:
        return {"vehicle_refuses": health.reason or "the vehicle does not accept commands"}
    if health.link_loss_hazard:
        return {"link_loss_hazard": health.link_loss_hazard}
    return {}


class Supervisor:
    """See the module docstring. `config` is a follower.config.SupervisorSection (or anything with
    frame_max_age_ms, odometry_max_age_ms, holdoff_ms and black_frame_level); `fence` the box whose
    margin it checks and which clamps the policy's commands (follower.core.fence.Fence; default: the
    default box)."""

    def __init__(self, config, fence: fence_law.Fence | None = None, *, nan_latch_count: int = 3,
                 nan_window_s: float = 10.0) -> None:
        self.frame_max_age = config.frame_max_age_ms / 1000.0
        self.odometry_max_age = config.odometry_max_age_ms / 1000.0
        self.holdoff = config.holdoff_ms / 1000.0
        self.black_level = getattr(config, "black_frame_level", 8.0)
        self.fence = fence if fence is not None else fence_law.Fence()
        self.nan_latch_count = nan_latch_count
        self.nan_window_s = nan_window_s
        self.state = State.PASSIVE
        self.reason = "start"
        self.faults: tuple[Fault, ...] = ()
        self.fault_details: tuple[str, ...] = ()
        self.latched = False
        self._auto_resume = False  # operator wants ENGAGED; HOLD is only waiting for faults to clear
        self._stepped = False
        self._airborne = False  # as the link said at the last step
        self._was_flying = False  # the state at the last observe() was a flying one
        self._clear_since: float | None = None  # first tick of the current fault-free run
        self._nonfinite: deque[float] = deque()
        self._pending: list[Transition] = []

    @property
    def flying(self) -> bool:
        """ENGAGED or HOLD: the vehicle is ours, and a stop hovers it."""
        return self.state in FLYING

    # -- before the policy runs ---------------------------------------------------------------

    def observe(self, now: float, frame: Frame | None, sample: OdometrySample | None) -> Observation:
        """The tick's frame and odometry as the supervisor sees them before the policy runs: the frame's
        verdict, the fence margin, whether the policy runs (ENGAGED or HOLD, on usable inputs) and
        whether it forgets its earlier flight first (the first flying tick after PASSIVE or LANDING)."""
        odo = sample.odometry if sample else None
        implausible = sample.implausible if sample else None
        if implausible is None and odo is not None and not odo.is_finite:  # a link that checks nothing
            implausible = "odometry is not finite"
        verdict = judge_frame(frame.image, self.black_level, fault=frame.fault) if frame else None
        position = odo.position if odo and implausible is None else None
        outside = bool(position is not None and np.all(np.isfinite(position))
                       and fence_law.outside_margin(position, self.fence))
        usable = verdict is not None and not (verdict.black or verdict.corrupt)
        usable = usable and odo is not None and odo.is_finite and implausible is None
        flying = self.flying
        forget = flying and not self._was_flying
        self._was_flying = flying
        return Observation(frame.time if frame else None, sample.time if sample else None, verdict, implausible,
                           outside, bool(sample and sample.landed), run_policy=usable and flying, forget=forget)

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
        why = f": {inputs.frame_reason}" if inputs.frame_reason else ""
        for fault, present, detail in (
            (Fault.ODOMETRY_IMPLAUSIBLE, inputs.odometry_implausible is not None, inputs.odometry_implausible),
            (Fault.FRAME_BLACK, inputs.frame_black, "frame is black" + why),
            (Fault.FRAME_CORRUPT, inputs.frame_corrupt, "frame is corrupt" + why),
            (Fault.OUTPUT_NONFINITE, not inputs.output_finite, "policy output is not finite"),
            (Fault.OUTPUT_LATE, inputs.output_late, "policy output missed its deadline"),
            (Fault.OUTSIDE_MARGIN, inputs.outside_margin, "outside the fence margin"),
            (Fault.LINK_LOST, inputs.link_lost is not None, inputs.link_lost),
            (Fault.VEHICLE_REFUSES, inputs.vehicle_refuses is not None, inputs.vehicle_refuses),
            (Fault.LINK_LOSS_HAZARD, inputs.link_loss_hazard is not None, inputs.link_loss_hazard),
        ):
            if present:
                found.append((fault, detail))
        return found

    def _repeated_nonfinite(self, now: float, nonfinite: bool) -> bool:
        if nonfinite:
            self._nonfinite.append(now)
        while self._nonfinite and now - self._nonfinite[0] > self.nan_window_s:
            self._nonfinite.popleft()
        return len(self._nonfinite) >= self.nan_latch_count

    # -- transitions --------------------------------------------------------------------------

    def _fire(self, now: float, event: Event, reason: str) -> None:
        """Take the table's transition for `event` in the current state (a refused one is a bug)."""
        target = TRANSITIONS.get((self.state, event))
        if target is None:
            raise SupervisorError(f"{event.value} in {self.state.value}: {REFUSED[(self.state, event)]}")
        if target is not self.state:
            self._pending.append(Transition(now, self.state, target, reason, event))
        self.state = target
        self.reason = reason

    def _held_off(self, now: float) -> bool:
        return not self.faults and self._clear_since is not None and now - self._clear_since >= self.holdoff

    def _tick_events(self, now: float, inputs: TickInputs, found, serious: list[str]):
        """(event, reason) a step has found, most urgent first; the first the state has a transition
        for is taken, the others are refused (and change nothing)."""
        if inputs.landed:
            yield Event.LANDED, "landed"
        if inputs.vehicle_refuses is not None and inputs.link_lost is None:
            # A pilot took the vehicle (or it disarmed): our control ends here, for good.
            yield Event.VEHICLE_TAKEN, f"vehicle stopped accepting commands: {inputs.vehicle_refuses}"
        if serious and not self.latched:
            yield Event.LATCH, f"{'; '.join(serious)}: needs an operator engage"
        if found:
            yield Event.FAULT, "; ".join(self.fault_details)
        if self._auto_resume and self._held_off(now):
            yield Event.CLEAR, f"faults clear for {self.holdoff * 1000:.0f} ms"

    def _take(self, now: float, event: Event, reason: str) -> None:
        """A step's event, with what it does besides the transition."""
        if event is Event.VEHICLE_TAKEN:
            self._auto_resume = False
            self.latched = False
        elif event is Event.LATCH:
            self.latched = True
            self._auto_resume = False
        elif event is Event.FAULT and self.state is State.HOLD and not self._auto_resume:
            return  # an operator's (or a latched) hold keeps its own reason
        self._fire(now, event, reason)

    def step(self, now: float, inputs: TickInputs) -> Decision:
        found = self._faults(now, inputs)
        self.faults = tuple(f for f, _ in found)
        self.fault_details = tuple(d for _, d in found)
        self._stepped = True
        self._airborne = inputs.airborne
        if found:
            self._clear_since = None
        elif self._clear_since is None:
            self._clear_since = now

        serious = [d for f, d in found if f in SERIOUS]
        if self._repeated_nonfinite(now, not inputs.output_finite):
            serious.append(f"policy output not finite {len(self._nonfinite)} times "
                           f"within {self.nan_window_s:g} s")
        for event, reason in self._tick_events(now, inputs, found, serious):
            if (self.state, event) in TRANSITIONS:
                self._take(now, event, reason)
                break

        resume_in = None
        if self.state is State.HOLD and self._auto_resume and not self.faults and self._clear_since is not None:
            resume_in = max(0.0, self.holdoff - (now - self._clear_since))
        transitions, self._pending = self._pending, []
        frame_reason = inputs.frame_reason if (inputs.frame_black or inputs.frame_corrupt) else None
        return Decision(self.state, _OUTPUTS[self.state], self.faults, self.reason, transitions,
                        self.latched, resume_in, frame_reason)

    # -- what goes out ------------------------------------------------------------------------

    def command(self, decision: Decision, control, odometry) -> Command:
        """What to send for `decision`: the policy's `control` (None: it gave nothing) through the fence,
        at the vehicle's `odometry` (follower.core.types.Odometry), or the hover, the landing or nothing."""
        if decision.output is Output.NOTHING:
            return Command(CommandSource.NOTHING)
        if decision.output is Output.LAND:
            return Command(CommandSource.LAND, land=decision.land)
        if decision.output is Output.HOVER:
            return Command(CommandSource.HOLD, HOVER.as_array())
        if control is None:
            return Command(CommandSource.NO_OUTPUT, HOVER.as_array())
        velocity = odometry.velocity_world[:2] if odometry.velocity_world is not None else None
        hover = fence_law.hover_reason(control, odometry.position, velocity, odometry.yaw, self.fence)
        u = fence_law.clamp(control, odometry.position, velocity, odometry.yaw, self.fence)
        if hover is not None:
            return Command(CommandSource.FENCE_HOVER, u, fence=hover)
        limited = not np.allclose(u, np.asarray(control, dtype=np.float64).reshape(4), rtol=0.0, atol=1e-9)
        return Command(CommandSource.FENCE_LIMIT if limited else CommandSource.POLICY, u)

    # -- operator -----------------------------------------------------------------------------

    def request(self, now: float, command: Request | str) -> Reply:
        """An operator request; refused ones change nothing and say why."""
        try:
            request = Request(command)
        except ValueError:
            return Reply(False, f"unknown request {command!r}; one of {', '.join(REQUESTS)}")
        return {Request.ENGAGE: self._engage, Request.HOLD: self._hold, Request.LAND: self._land,
                Request.RELEASE: self._release}[request](now)

    def _refusal(self, event: Event) -> Reply | None:
        refused = REFUSED.get((self.state, event))
        return None if refused is None else Reply(False, refused)

    def _engage(self, now: float) -> Reply:
        if self.state is State.ENGAGED:
            return Reply(True, "already engaged")
        if refused := self._refusal(Event.ENGAGE):
            return refused
        if not self._stepped:
            return Reply(False, "no inputs yet")
        if self.faults:
            return Reply(False, "cannot engage: " + "; ".join(self.fault_details))
        self.latched = False
        self._auto_resume = True
        self._nonfinite.clear()  # the operator has seen the NaN latch; count afresh
        if self._held_off(now):
            self._fire(now, Event.ENGAGE, "operator engage")
            return Reply(True, "engaged")
        wait = self.holdoff - (now - self._clear_since)
        self._fire(now, Event.ENGAGE_WAITING, "operator engage: waiting for the hold-off")
        return Reply(True, f"engaging after {wait * 1000:.0f} ms of hold-off")

    def _hold(self, now: float) -> Reply:
        self._auto_resume = False
        self._fire(now, Event.HOLD, "operator hold")
        return Reply(True, "holding")

    def _land(self, now: float) -> Reply:
        if self.state is State.LANDING:
            return Reply(True, "already landing")
        if self.state is State.PASSIVE:
            # Not ours to fly, but an operator may still ask the vehicle to land itself.
            if not self._airborne:
                return Reply(False, "passive: the vehicle is not under our control, and not airborne: nothing to land")
            self._fire(now, Event.LAND, "operator land: passive, the vehicle lands itself")
            return Reply(True, "passive: asking the vehicle to land itself")
        self._auto_resume = False
        self._fire(now, Event.LAND, "operator land")
        return Reply(True, "landing")

    def _release(self, now: float) -> Reply:
        if self.state is State.PASSIVE:
            return Reply(True, "already passive")
        if refused := self._refusal(Event.RELEASE):
            return refused
        self._auto_resume = False
        self.latched = False
        self._fire(now, Event.RELEASE, "operator release")
        return Reply(True, "passive")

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
