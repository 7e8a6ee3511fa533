"""The supervisor's transition table, its enums, and the decisions it took over from the tick: the frame
verdict and its reason, the fence margin, forgetting on engage, landing from PASSIVE, the command and
why it is what it is."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from follower.config import SupervisorSection
from follower.core.fence import Fence
from follower.core.io import Connection, Frame, LinkHealth, OdometrySample
from follower.core.supervisor import (
    REFUSED,
    TRANSITIONS,
    CommandSource,
    Event,
    Fault,
    Output,
    Request,
    State,
    Supervisor,
    SupervisorError,
    TickInputs,
    check_table,
    link_faults,
)
from follower.core.types import Odometry

CFG = SupervisorSection()  # hold-off 500 ms
DT = 1.0 / 30.0


def good(now: float, **kw) -> TickInputs:
    return TickInputs(**{"frame_time": now - 0.02, "odometry_time": now - 0.1, **kw})


def in_state(state: State, now: float = 10.0, **inputs) -> Supervisor:
    """A supervisor brought to `state` by requests and clean ticks (the vehicle airborne)."""
    sup = Supervisor(CFG)
    t = now - 1.0
    while t < now:
        sup.step(t, good(t, airborne=True, **inputs))
        t += DT
    if state is State.ENGAGED:
        assert sup.request(now, Request.ENGAGE).ok
    elif state is State.HOLD:
        assert sup.request(now, Request.HOLD).ok
    elif state is State.LANDING:
        assert sup.request(now, Request.ENGAGE).ok and sup.request(now, Request.LAND).ok
    sup.step(now, good(now, airborne=True, **inputs))
    assert sup.state is state
    return sup


# -- the table ---------------------------------------------------------------------------------


def test_every_state_and_event_pair_is_either_defined_or_refused():
    pairs = set(itertools.product(State, Event))
    assert set(TRANSITIONS) | set(REFUSED) == pairs
    assert not set(TRANSITIONS) & set(REFUSED)
    assert all(isinstance(target, State) for target in TRANSITIONS.values())
    assert all(isinstance(why, str) and why for why in REFUSED.values())
    check_table()  # what the module runs when it is imported


@pytest.mark.parametrize("broken", ["missing", "both", "unknown"])
def test_the_table_check_refuses_a_table_with_a_hole_an_overlap_or_a_stranger(broken):
    transitions, refused = dict(TRANSITIONS), dict(REFUSED)
    if broken == "missing":
        del transitions[(State.HOLD, Event.CLEAR)]
    elif broken == "both":
        refused[(State.HOLD, Event.CLEAR)] = "no"
    else:
        transitions[("flying", Event.CLEAR)] = State.HOLD
    with pytest.raises(AssertionError, match="supervisor table"):
        check_table(transitions, refused)


def test_requests_are_events_of_the_same_name():
    assert {r.value for r in Request} <= {e.value for e in Event}
    assert all(Event(r.value) for r in Request)


@pytest.mark.parametrize("state, asked", list(itertools.product(State, Request)))
def test_each_request_in_each_state_goes_where_the_table_says_or_is_refused_with_its_reason(state, asked):
    sup = in_state(state)
    before = (sup.state, sup.reason, sup.latched, sup._auto_resume)
    ok, message = sup.request(10.05, asked)
    event = Event(asked.value)
    if (state, event) in REFUSED:
        assert not ok and message == REFUSED[(state, event)]
        assert (sup.state, sup.reason, sup.latched, sup._auto_resume) == before
    else:
        assert ok, message
        # An engage within the hold-off waits in HOLD (engage_waiting): the table says so too.
        targets = {TRANSITIONS[(state, event)], TRANSITIONS.get((state, Event.ENGAGE_WAITING))}
        assert sup.state in targets


def test_requests_may_be_the_enum_or_its_word_and_nothing_else():
    sup = in_state(State.PASSIVE)
    assert sup.request(10.1, "hold") == (True, "holding") and sup.state is State.HOLD
    assert sup.request(10.2, Request.ENGAGE).ok and sup.state is State.ENGAGED
    ok, message = sup.request(10.3, "ENGAGE")
    assert not ok and "unknown request" in message and "engage, hold, land, release" in message


def test_every_transition_names_the_event_that_made_it():
    sup = in_state(State.ENGAGED)
    d = sup.step(10.1, good(10.1, frame_black=True))
    assert [(t.source, t.target, t.event) for t in d.transitions] == [(State.ENGAGED, State.HOLD, Event.FAULT)]
    d = sup.step(10.7, good(10.7))
    d = sup.step(11.3, good(11.3))
    assert [(t.source, t.target, t.event) for t in d.transitions] == [(State.HOLD, State.ENGAGED, Event.CLEAR)]
    sup.request(11.4, "land")
    d = sup.step(11.4, good(11.4, landed=True))
    assert [t.event for t in d.transitions] == [Event.LAND, Event.LANDED]


def test_firing_a_refused_event_is_a_bug_that_raises():
    sup = in_state(State.LANDING)
    with pytest.raises(SupervisorError, match="engage in landing: landing: send hold first"):
        sup._fire(10.1, Event.ENGAGE, "a bug")
    assert sup.state is State.LANDING


def test_faults_are_the_enum_and_keep_their_words():
    sup = in_state(State.ENGAGED)
    d = sup.step(10.1, good(10.1, output_late=True, odometry_time=None))
    assert d.faults == (Fault.ODOMETRY_MISSING, Fault.OUTPUT_LATE)
    assert all(isinstance(f, Fault) for f in d.faults)
    assert d.faults == ("odometry_missing", "output_late") and f"{d.faults[0]}" == "odometry_missing"


# -- land in PASSIVE goes through the supervisor -----------------------------------------------


def test_land_in_passive_asks_an_airborne_vehicle_to_land_itself_with_a_transition():
    sup = in_state(State.PASSIVE)
    ok, message = sup.request(10.1, "land")
    assert ok and "land itself" in message and sup.state is State.LANDING
    d = sup.step(10.1, good(10.1, airborne=True))
    [tr] = d.transitions
    assert (tr.source, tr.target, tr.event) == (State.PASSIVE, State.LANDING, Event.LAND)
    assert "passive" in tr.reason and d.output is Output.LAND and d.land
    assert sup.command(d, None, None).land
    d = sup.step(10.2, good(10.2, airborne=True))
    assert d.state is State.LANDING and not d.land and not sup.command(d, None, None).land  # asked once
    d = sup.step(12.0, good(12.0, landed=True))
    assert d.state is State.PASSIVE and d.transitions[0].event is Event.LANDED


def test_land_in_passive_on_the_ground_is_refused_and_changes_nothing():
    sup = Supervisor(CFG)
    sup.step(1.0, good(1.0, airborne=False))
    ok, message = sup.request(1.0, "land")
    assert not ok and "not airborne: nothing to land" in message
    d = sup.step(1.1, good(1.1))
    assert d.state is State.PASSIVE and d.transitions == []


# -- the frame verdict and its reason ----------------------------------------------------------


def picture():
    rows, cols = np.mgrid[0:60, 0:108]
    shading = 100 * (0.6 + 0.4 * np.sin(cols / 15.0)[..., None] * np.cos(rows / 11.0)[..., None])
    return np.clip(shading + np.random.default_rng(0).normal(0, 2.5, (60, 108, 3)), 0, 255).astype(np.uint8)


def sample(now: float, position=(0.0, 0.0, 1.2), velocity=(0.0, 0.0, 0.0), **kw) -> OdometrySample:
    return OdometrySample(Odometry(0.0, 0.0, yaw=0.0, position=position, velocity_world=velocity), now - 0.05, **kw)


def test_observe_judges_the_frame_and_its_reason_reaches_the_faults_and_the_decision():
    sup = in_state(State.ENGAGED)
    grey = np.full((60, 108, 3), 128, np.uint8)
    seen = sup.observe(10.1, Frame(grey, 10.09, 1), sample(10.1))
    assert seen.verdict.corrupt and "one flat colour" in seen.verdict.reason and not seen.run_policy
    d = sup.step(10.1, seen.inputs())
    assert d.state is State.HOLD and d.faults == (Fault.FRAME_CORRUPT,)
    assert d.reason.startswith("frame is corrupt: frame is one flat colour") and "one flat colour" in d.frame_reason
    ok, message = sup.request(10.1, "engage")
    assert not ok and "one flat colour" in message
    # The source's own verdict (a picture of the wrong size) is the reason where it gave one.
    seen = sup.observe(10.2, Frame(picture(), 10.19, 2, fault="picture 2x2 is below the minimum 108x60"), sample(10.2))
    assert sup.step(10.2, seen.inputs()).frame_reason == "picture 2x2 is below the minimum 108x60"
    seen = sup.observe(10.3, Frame(picture(), 10.29, 3), sample(10.3))
    assert seen.run_policy and sup.step(10.3, seen.inputs()).frame_reason is None


def test_observe_checks_the_fence_margin_on_plausible_finite_positions_only():
    sup = Supervisor(CFG, Fence(x=(-0.6, 0.6), margin=0.1))
    frame = Frame(picture(), 0.99, 1)
    assert sup.observe(1.0, frame, sample(1.0, position=(-1.0, 0.0, 1.2))).outside_margin
    assert not sup.observe(1.0, frame, sample(1.0, position=(-0.65, 0.0, 1.2))).outside_margin
    assert not sup.observe(1.0, frame, sample(1.0, position=(math.nan, 0.0, 1.2))).outside_margin
    assert not sup.observe(1.0, frame, sample(1.0, position=(-1.0, 0.0, 1.2), implausible="40 m/s")).outside_margin


def test_the_policy_forgets_on_the_first_flying_tick_of_each_flight_and_runs_only_while_flying():
    sup = Supervisor(CFG)
    frame = Frame(picture(), 0.0, 0)
    forgets, runs = [], []
    for k in range(40):
        now = 1.0 + k * DT
        if k == 10:
            sup.request(now, "hold")
        if k == 20:
            sup.request(now, "release")
        if k == 30:
            sup.request(now, "hold")
        seen = sup.observe(now, Frame(frame.image, now - 0.01, k), sample(now))
        forgets.append(seen.forget)
        runs.append(seen.run_policy)
        sup.step(now, seen.inputs())
    assert [k for k, f in enumerate(forgets) if f] == [10, 30]
    assert runs == [False] * 10 + [True] * 10 + [False] * 10 + [True] * 10


def test_link_faults_are_the_supervisors_reading_of_the_link():
    assert link_faults(LinkHealth(Connection.LOST, reason="no heartbeat")) == {"link_lost": "vehicle link lost: no heartbeat"}
    assert link_faults(LinkHealth(Connection.CONNECTED, reason="disarmed")) == {"vehicle_refuses": "disarmed"}
    assert link_faults(LinkHealth(Connection.CONNECTED, accepts_commands=True, link_loss_hazard="lands")) == \
        {"link_loss_hazard": "lands"}
    assert link_faults(LinkHealth(Connection.CONNECTED, accepts_commands=True)) == {}


# -- the command and why it is what it is -------------------------------------------------------


def odometry(position=(0.0, 0.0, 1.2), velocity=(0.0, 0.0, 0.0)):
    return Odometry(0.0, 0.0, yaw=0.0, position=position, velocity_world=velocity)


def test_a_fence_hover_and_a_policys_zero_are_the_same_numbers_and_different_sources():
    sup = in_state(State.ENGAGED)
    d = sup.step(10.1, good(10.1))
    zero = sup.command(d, np.zeros(4), odometry())
    fenced = sup.command(d, np.array([0.5, 0.0, 0.0, 0.0]), odometry(velocity=None))
    assert zero.values.tolist() == fenced.values.tolist() == [0.0, 0.0, 0.0, 0.0]
    assert zero.source is CommandSource.POLICY and not zero.hover
    assert fenced.source is CommandSource.FENCE_HOVER and fenced.fence == "the velocity is unknown" and not fenced.hover
    limited = sup.command(d, np.array([5.0, 0.0, 0.0, 0.0]), odometry())
    assert limited.source is CommandSource.FENCE_LIMIT and limited.values[0] == pytest.approx(1.0)
    assert sup.command(d, None, odometry()).source is CommandSource.NO_OUTPUT


def test_the_command_of_each_state():
    for state, source, values in [(State.PASSIVE, CommandSource.NOTHING, None), (State.LANDING, CommandSource.LAND, None),
                                  (State.HOLD, CommandSource.HOLD, [0.0] * 4)]:
        sup = in_state(state)
        command = sup.command(sup.step(10.1, good(10.1)), np.ones(4), odometry())
        assert command.source is source
        assert (command.values.tolist() if command.values is not None else None) == values
        assert command.hover == (state is State.HOLD)


def test_non_finite_odometry_is_a_fault_even_from_a_link_that_checks_nothing():
    """A link without plausibility checks (the in-process simulated one) may hand over a NaN velocity:
    the supervisor holds on it with a reason, instead of staying ENGAGED on a hover nobody explains."""
    sup = in_state(State.ENGAGED)
    bad = OdometrySample(Odometry(math.nan, 0.0, yaw=0.0, position=(0.0, 0.0, 1.2)), 10.05)
    seen = sup.observe(10.1, Frame(picture(), 10.09, 1), bad)
    assert not seen.run_policy
    d = sup.step(10.1, seen.inputs())
    assert d.state is State.HOLD and d.faults == (Fault.ODOMETRY_IMPLAUSIBLE,) and "not finite" in d.reason
    seen = sup.observe(10.2, Frame(picture(), 10.19, 2), sample(10.2))
    assert seen.run_policy  # a finite sample is flown on again
