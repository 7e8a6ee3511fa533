"""The supervisor on a virtual clock: every state, request, fault threshold and hold-off."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from follower.config import SupervisorSection
from follower.core.supervisor import (
    Fault,
    Output,
    State,
    Supervisor,
    TickInputs,
    judge_frame,
)

CFG = SupervisorSection()  # frame 150 ms, odometry 500 ms, hold-off 500 ms
DT = 1.0 / 30.0


def good(now: float, **kw) -> TickInputs:
    """Inputs that are all fresh at `now`."""
    base = dict(frame_time=now - 0.02, odometry_time=now - 0.1)
    base.update(kw)
    return TickInputs(**base)


def run(sup: Supervisor, t0: float, t1: float, **kw):
    """Tick from t0 up to (not including) t1 with the same kind of inputs; returns the last decision
    and every transition."""
    t, d, transitions = t0, None, []
    while t < t1 - 1e-9:
        d = sup.step(t, good(t, **kw))
        transitions += d.transitions
        t += DT
    return d, transitions


def engaged(t: float = 10.0) -> Supervisor:
    sup = Supervisor(CFG)
    run(sup, t - 1.0, t)
    assert sup.request(t, "engage").ok
    d = sup.step(t, good(t))
    assert d.state is State.ENGAGED and d.fly
    return sup


# -- start, outputs -----------------------------------------------------------------------------


def test_starts_passive_and_sends_nothing():
    sup = Supervisor(CFG)
    assert sup.state is State.PASSIVE
    d = sup.step(0.0, good(0.0))
    assert d.state is State.PASSIVE and d.output is Output.NOTHING and not d.fly
    assert d.transitions == [] and d.faults == ()


def test_passive_stays_passive_on_good_inputs_forever():
    sup = Supervisor(CFG)
    d, transitions = run(sup, 0.0, 5.0)
    assert d.state is State.PASSIVE and transitions == []


def test_engage_after_clean_inputs_is_immediate():
    sup = Supervisor(CFG)
    run(sup, 0.0, 1.0)
    reply = sup.request(1.0, "engage")
    assert reply.ok and reply.message == "engaged"
    d = sup.step(1.0 + DT, good(1.0 + DT))
    assert d.state is State.ENGAGED and d.output is Output.POLICY and d.fly
    [tr] = d.transitions
    assert (tr.source, tr.target, tr.reason, tr.time) == (State.PASSIVE, State.ENGAGED, "operator engage", 1.0)


def test_engage_before_any_tick_is_refused():
    sup = Supervisor(CFG)
    ok, message = sup.request(0.0, "engage")
    assert not ok and "no inputs" in message and sup.state is State.PASSIVE


def test_engage_refused_while_a_fault_is_present():
    sup = Supervisor(CFG)
    sup.step(1.0, good(1.0, frame_black=True))
    ok, message = sup.request(1.0, "engage")
    assert not ok and "black" in message
    d = sup.step(1.0 + DT, good(1.0 + DT))
    assert d.state is State.PASSIVE and d.transitions == []


def test_engage_within_holdoff_waits_in_hold_then_engages():
    sup = Supervisor(CFG)
    sup.step(0.0, good(0.0, frame_black=True))
    sup.step(0.1, good(0.1))  # clear from 0.1
    reply = sup.request(0.2, "engage")
    assert reply.ok and "hold-off" in reply.message
    d = sup.step(0.599, good(0.599))
    assert d.state is State.HOLD and d.output is Output.HOVER
    assert d.resume_in == pytest.approx(0.001)
    assert [(t.source, t.target) for t in d.transitions] == [(State.PASSIVE, State.HOLD)]
    d = sup.step(0.6, good(0.6))
    assert d.state is State.ENGAGED and d.fly
    assert [(t.source, t.target) for t in d.transitions] == [(State.HOLD, State.ENGAGED)]


# -- freshness thresholds -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, limit, fault",
    [("frame_time", 0.150, Fault.FRAME_STALE), ("odometry_time", 0.500, Fault.ODOMETRY_STALE)],
)
def test_age_thresholds_just_below_and_just_above(field, limit, fault):
    now = 100.0
    sup = engaged(now)
    d = sup.step(now + 0.01, good(now + 0.01, **{field: now + 0.01 - (limit - 1e-4)}))
    assert d.fly and d.faults == ()
    d = sup.step(now + 0.03, good(now + 0.03, **{field: now + 0.03 - (limit + 1e-4)}))
    assert not d.fly and d.state is State.HOLD and d.faults == (fault.value,)
    [tr] = d.transitions
    assert tr.source is State.ENGAGED and tr.target is State.HOLD and "old" in tr.reason


def test_age_exactly_at_the_limit_is_fresh():
    # 125 ms and 0.875 are exact in binary floating point, so the age equals the limit exactly.
    sup = Supervisor(SupervisorSection(frame_max_age_ms=125, odometry_max_age_ms=125))
    assert sup.step(1.0, TickInputs(frame_time=0.875, odometry_time=0.875)).faults == ()


def test_default_thresholds_are_150_and_500_ms():
    sup = Supervisor(SupervisorSection())
    assert sup.frame_max_age == pytest.approx(0.150) and sup.odometry_max_age == pytest.approx(0.500)


def test_custom_thresholds_from_config():
    sup = Supervisor(SupervisorSection(frame_max_age_ms=50, odometry_max_age_ms=80, holdoff_ms=0))
    sup.step(0.0, TickInputs(frame_time=-0.049, odometry_time=-0.079))
    assert sup.faults == ()
    sup.step(1.0, TickInputs(frame_time=0.949, odometry_time=0.919))
    assert sup.faults == (Fault.FRAME_STALE.value, Fault.ODOMETRY_STALE.value)


@pytest.mark.parametrize("field, fault", [("frame_time", Fault.FRAME_MISSING), ("odometry_time", Fault.ODOMETRY_MISSING)])
def test_missing_input_is_a_fault(field, fault):
    sup = engaged()
    d = sup.step(10.1, good(10.1, **{field: None}))
    assert not d.fly and fault.value in d.faults


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_time_is_a_fault(bad):
    # A NaN age compares false against the limit; it must still count as stale.
    sup = engaged()
    d = sup.step(10.1, good(10.1, frame_time=bad))
    assert not d.fly and Fault.FRAME_STALE.value in d.faults


def test_input_from_the_future_is_a_fault_beyond_tolerance():
    sup = engaged()
    assert sup.step(10.1, good(10.1, frame_time=10.104)).fly
    d = sup.step(10.2, good(10.2, frame_time=10.206))
    assert not d.fly and "ahead" in d.reason


# -- every other fault --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kw, fault",
    [
        (dict(frame_black=True), Fault.FRAME_BLACK),
        (dict(frame_corrupt=True), Fault.FRAME_CORRUPT),
        (dict(output_finite=False), Fault.OUTPUT_NONFINITE),
        (dict(output_late=True), Fault.OUTPUT_LATE),
        (dict(outside_margin=True), Fault.OUTSIDE_MARGIN),
    ],
)
def test_each_fault_forces_hold_on_the_same_tick(kw, fault):
    sup = engaged()
    d = sup.step(10.1, good(10.1, **kw))
    assert d.state is State.HOLD and d.output is Output.HOVER and not d.fly
    assert d.faults == (fault.value,)
    assert len(d.transitions) == 1 and d.transitions[0].target is State.HOLD


def test_several_faults_are_all_reported():
    sup = engaged()
    d = sup.step(10.1, good(10.1, frame_black=True, output_late=True, odometry_time=None))
    assert set(d.faults) == {Fault.FRAME_BLACK, Fault.OUTPUT_LATE, Fault.ODOMETRY_MISSING}
    assert "black" in d.reason and "deadline" in d.reason


# -- hold-off -----------------------------------------------------------------------------------


def test_recovers_after_exactly_the_holdoff():
    sup = engaged(10.0)
    sup.step(10.1, good(10.1, frame_black=True))
    sup.step(10.2, good(10.2))  # clear since 10.2
    assert sup.step(10.699, good(10.699)).state is State.HOLD  # 499 ms
    d = sup.step(10.7, good(10.7))  # 500 ms
    assert d.state is State.ENGAGED and d.fly
    assert d.transitions[0].reason == "faults clear for 500 ms"


def test_reason_in_hold_follows_the_current_fault():
    sup = engaged(10.0)
    sup.step(10.1, good(10.1, frame_black=True))
    d = sup.step(10.2, good(10.2, output_late=True))
    assert d.state is State.HOLD and "deadline" in d.reason and d.transitions == []


def test_fault_returning_during_holdoff_restarts_it():
    sup = engaged(10.0)
    sup.step(10.1, good(10.1, output_late=True))
    sup.step(10.2, good(10.2))
    sup.step(10.5, good(10.5, output_late=True))  # back again
    sup.step(10.6, good(10.6))  # clear since 10.6
    assert sup.step(11.0, good(11.0)).state is State.HOLD
    assert sup.step(11.1, good(11.1)).state is State.ENGAGED


def test_zero_holdoff_resumes_on_the_next_clean_tick():
    sup = Supervisor(SupervisorSection(holdoff_ms=0))
    sup.step(0.0, good(0.0))
    sup.request(0.0, "engage")
    sup.step(0.1, good(0.1, frame_corrupt=True))
    assert sup.step(0.2, good(0.2)).state is State.ENGAGED


def test_long_holdoff_from_config():
    sup = Supervisor(SupervisorSection(holdoff_ms=2000))
    run(sup, 0.0, 3.0)
    sup.request(3.0, "engage")
    sup.step(3.1, good(3.1, frame_black=True))
    d, _ = run(sup, 3.2, 5.19)
    assert d.state is State.HOLD
    assert sup.step(5.2, good(5.2)).state is State.ENGAGED


# -- serious faults latch -----------------------------------------------------------------------


def test_outside_margin_needs_an_operator_engage():
    sup = engaged(10.0)
    d = sup.step(10.1, good(10.1, outside_margin=True))
    assert d.state is State.HOLD and d.latched and "operator" in d.reason
    d, transitions = run(sup, 10.2, 15.0)  # fault long gone: still holding
    assert d.state is State.HOLD and d.latched and transitions == [] and d.resume_in is None
    assert sup.request(15.0, "engage").ok
    d = sup.step(15.0, good(15.0))
    assert d.state is State.ENGAGED and not d.latched


def test_engage_refused_while_outside_margin():
    sup = engaged(10.0)
    sup.step(10.1, good(10.1, outside_margin=True))
    ok, message = sup.request(10.1, "engage")
    assert not ok and "margin" in message and sup.state is State.HOLD and sup.latched


def test_single_nan_recovers_but_repeated_nan_latches():
    sup = engaged(10.0)
    sup.step(10.1, good(10.1, output_finite=False))
    d, _ = run(sup, 10.2, 11.0)
    assert d.state is State.ENGAGED  # one NaN: ordinary fault
    sup.step(11.0, good(11.0, output_finite=False))
    run(sup, 11.1, 12.0)
    d = sup.step(12.0, good(12.0, output_finite=False))  # third within 10 s
    assert d.latched and "3 times" in d.reason
    d, _ = run(sup, 12.1, 20.0)
    assert d.state is State.HOLD and d.latched
    assert sup.request(20.0, "engage").ok
    assert sup.step(20.0, good(20.0)).state is State.ENGAGED


def test_nan_outside_the_window_does_not_accumulate():
    sup = Supervisor(CFG, nan_latch_count=2, nan_window_s=1.0)
    run(sup, 0.0, 1.0)
    sup.request(1.0, "engage")
    sup.step(1.0, good(1.0, output_finite=False))
    run(sup, 1.1, 2.05)
    d = sup.step(2.05, good(2.05, output_finite=False))  # 1.05 s after the first
    assert not d.latched
    d = sup.step(2.1, good(2.1, output_finite=False))  # 50 ms after the second
    assert d.latched


def test_operator_engage_resets_the_nan_count():
    sup = Supervisor(CFG, nan_latch_count=2)
    run(sup, 0.0, 1.0)
    sup.request(1.0, "engage")
    sup.step(1.0, good(1.0, output_finite=False))
    sup.step(1.1, good(1.1, output_finite=False))
    assert sup.latched
    run(sup, 1.2, 2.0)
    sup.request(2.0, "engage")
    sup.step(2.0, good(2.0))
    d = sup.step(2.1, good(2.1, output_finite=False))  # one NaN after the engage: not latched
    assert d.state is State.HOLD and not d.latched


# -- operator hold, land, release ---------------------------------------------------------------


def test_hold_from_engaged_does_not_resume_on_its_own():
    sup = engaged(10.0)
    assert sup.request(10.1, "hold") == (True, "holding")
    d, _ = run(sup, 10.1, 13.0)
    assert d.state is State.HOLD and d.resume_in is None
    assert d.reason == "operator hold"


def test_hold_during_fault_cancels_the_auto_resume():
    sup = engaged(10.0)
    sup.step(10.1, good(10.1, frame_black=True))
    sup.request(10.15, "hold")
    d, _ = run(sup, 10.2, 12.0)
    assert d.state is State.HOLD


def test_hold_from_passive_hovers():
    sup = Supervisor(CFG)
    sup.step(0.0, good(0.0))
    assert sup.request(0.0, "hold").ok
    d = sup.step(0.1, good(0.1))
    assert d.state is State.HOLD and d.output is Output.HOVER
    assert d.transitions[0].source is State.PASSIVE


def test_land_from_engaged_and_from_hold_then_landed_goes_passive():
    for before in ("engaged", "hold"):
        sup = engaged(10.0)
        if before == "hold":
            sup.request(10.0, "hold")
        assert sup.request(10.1, "land") == (True, "landing")
        d = sup.step(10.1, good(10.1))
        assert d.state is State.LANDING and d.output is Output.LAND and not d.fly
        d, _ = run(sup, 10.2, 12.0)
        assert d.state is State.LANDING
        d = sup.step(12.0, good(12.0, landed=True))
        assert d.state is State.PASSIVE and d.output is Output.NOTHING
        assert d.transitions[-1].reason == "landed"


def test_landing_is_not_aborted_by_faults():
    sup = engaged(10.0)
    sup.request(10.0, "land")
    d = sup.step(10.1, good(10.1, frame_black=True, outside_margin=True, odometry_time=None))
    assert d.state is State.LANDING and d.output is Output.LAND and d.faults


def test_hold_aborts_a_landing():
    sup = engaged(10.0)
    sup.request(10.0, "land")
    assert sup.request(10.1, "hold").ok
    assert sup.step(10.1, good(10.1)).state is State.HOLD


def test_release_from_hold_goes_passive():
    sup = engaged(10.0)
    sup.request(10.0, "hold")
    assert sup.request(10.1, "release") == (True, "passive")
    d = sup.step(10.1, good(10.1))
    assert d.state is State.PASSIVE and d.output is Output.NOTHING


def test_landed_flag_outside_landing_changes_nothing():
    sup = engaged(10.0)
    assert sup.step(10.1, good(10.1, landed=True)).state is State.ENGAGED


# -- refused requests change nothing ------------------------------------------------------------


def _snapshot(sup: Supervisor):
    return (sup.state, sup.reason, sup.latched, sup._auto_resume, list(sup._pending))


@pytest.mark.parametrize(
    "setup, command, words",
    [
        ("passive", "land", "not under our control"),
        ("landing", "engage", "hold first"),
        ("engaged", "release", "hold first"),
        ("landing", "release", "hold first"),
        ("engaged", "takeoff", "unknown request"),
        ("passive", "", "unknown request"),
        ("hold", "ENGAGE", "unknown request"),
    ],
)
def test_invalid_requests_are_refused_with_a_message_and_no_change(setup, command, words):
    sup = engaged(10.0) if setup != "passive" else Supervisor(CFG)
    if setup == "passive":
        sup.step(10.0, good(10.0))
    elif setup == "landing":
        sup.request(10.0, "land")
    elif setup == "hold":
        sup.request(10.0, "hold")
    before = _snapshot(sup)
    ok, message = sup.request(10.05, command)
    assert not ok and words in message
    assert _snapshot(sup) == before


def test_repeated_requests_are_harmless():
    sup = engaged(10.0)
    assert sup.request(10.0, "engage") == (True, "already engaged")
    sup.request(10.0, "land")
    assert sup.request(10.0, "land") == (True, "already landing")
    d = sup.step(10.1, good(10.1))
    assert [(t.source, t.target) for t in d.transitions] == [(State.ENGAGED, State.LANDING)]


def test_transitions_are_returned_once():
    sup = engaged(10.0)
    d1 = sup.step(10.1, good(10.1, frame_black=True))
    d2 = sup.step(10.2, good(10.2, frame_black=True))
    assert len(d1.transitions) == 1 and d2.transitions == []


# -- properties ---------------------------------------------------------------------------------

_fresh = st.floats(-0.14, 0.0)  # mostly fresh, so that ENGAGED and flying are actually reached
_time = st.one_of(*[_fresh] * 8, st.none(), st.floats(-2.0, 2.0), st.sampled_from([math.nan, math.inf, -math.inf]))
_rare = st.sampled_from([False] * 12 + [True])
_inputs = st.builds(
    TickInputs,
    frame_time=_time,
    odometry_time=_time,
    frame_black=_rare,
    frame_corrupt=_rare,
    output_finite=st.sampled_from([True] * 12 + [False]),
    output_late=_rare,
    outside_margin=_rare,
    landed=_rare,
)
_event = st.one_of(
    st.tuples(st.just("tick"), st.one_of(st.floats(0.0, 0.1), st.floats(0.0, 1.0)), _inputs),
    st.tuples(st.just("tick"), st.floats(0.0, 0.1), st.just(TickInputs(frame_time=-0.01, odometry_time=-0.01))),
    st.tuples(st.just("request"), st.floats(0.0, 1.0), st.sampled_from(["engage", "engage", "hold", "land", "release", "x"])),
)
FLEW = []  # how many property runs reached a flying tick (checked below, so the property is not vacuous)


@settings(max_examples=300, deadline=None)
@given(st.lists(_event, max_size=60))
def test_property_never_flies_when_passive_or_faulted(events):
    sup = Supervisor(SupervisorSection(holdoff_ms=50))  # short, so that ENGAGED is reached often
    now = 0.0
    for kind, dt, payload in events:
        now += dt
        if kind == "request":
            sup.request(now, payload)
            continue
        inputs = TickInputs(
            frame_time=None if payload.frame_time is None else now + payload.frame_time,
            odometry_time=None if payload.odometry_time is None else now + payload.odometry_time,
            frame_black=payload.frame_black,
            frame_corrupt=payload.frame_corrupt,
            output_finite=payload.output_finite,
            output_late=payload.output_late,
            outside_margin=payload.outside_margin,
            landed=payload.landed,
        )
        d = sup.step(now, inputs)
        if d.state is State.PASSIVE:
            assert d.output is Output.NOTHING and not d.fly
        if d.faults:
            assert not d.fly
        assert d.fly == (d.state is State.ENGAGED)
        if d.fly:
            FLEW.append(1)


def test_property_runs_did_fly_sometimes():
    if not FLEW:
        test_property_never_flies_when_passive_or_faulted()
    assert FLEW


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 1.0), _inputs), max_size=60))
def test_property_passive_without_requests_stays_passive(ticks):
    sup = Supervisor(CFG)
    now = 0.0
    for dt, inputs in ticks:
        now += dt
        d = sup.step(now, inputs)
        assert d.state is State.PASSIVE and not d.fly and d.transitions == []


# -- judge_frame --------------------------------------------------------------------------------


def _frame(level=100):
    """A picture: smooth shading (a wall, a person) with a little sensor noise."""
    rng = np.random.default_rng(0)
    rows, cols = np.mgrid[0:60, 0:108]
    shading = level * (0.6 + 0.4 * np.sin(cols / 15.0)[..., None] * np.cos(rows / 11.0)[..., None])
    return np.clip(shading + rng.normal(0, level / 40, (60, 108, 3)), 0, 255).astype(np.uint8)


def test_judge_frame_good():
    assert judge_frame(_frame(), 8.0) == (False, False, None)


def test_judge_frame_black_threshold_just_below_and_above():
    f = np.full((60, 108, 3), 4, np.uint8)
    f[:, 54:] = 12  # a dim picture (two halves, not one flat colour) of mean exactly 8
    f[0, 0, 0] = 3  # mean 8 - 1/19440
    assert judge_frame(f, 8.0).black
    f[0, 0, 0] = 5  # mean 8 + 1/19440
    assert judge_frame(f, 8.0) == (False, False, None)


def test_judge_frame_black_frame_with_noise():
    f = _frame(level=3)
    v = judge_frame(f, 8.0)
    assert v.black and not v.corrupt and "mean" in v.reason


@pytest.mark.parametrize(
    "frame, words",
    [
        (np.full((60, 108, 3), 128, np.uint8), "one flat colour"),
        (np.broadcast_to(np.array([0, 158, 0], np.uint8), (60, 108, 3)).copy(), "about (0, 158, 0)"),
        # grey through an encoder: flat give or take compression noise
        ((128 + np.random.default_rng(2).integers(-3, 4, (60, 108, 3))).astype(np.uint8), "one flat colour"),
        (np.random.default_rng(1).integers(0, 256, (60, 108, 3), dtype=np.uint8), "noise"),
        (np.zeros((108, 60, 3), np.uint8), "shape"),
        (np.zeros((60, 108), np.uint8), "shape"),
        (np.full((60, 108, 3), np.nan, np.float32), "dtype"),
        (np.zeros((60, 108, 3), np.int16), "dtype"),
        (None, "not an array"),
        ([[1, 2, 3]], "not an array"),
    ],
)
def test_judge_frame_corrupt(frame, words):
    v = judge_frame(frame, 8.0)
    assert v.corrupt and not v.black and words in v.reason


# -- the vehicle link -----------------------------------------------------------------------------


def test_a_pilots_mode_change_ends_our_control_for_good():
    sup = engaged(10.0)
    d = sup.step(10.1, good(10.1, vehicle_refuses="mode LOITER: the pilot switched away from GUIDED_NOGPS"))
    assert d.state is State.PASSIVE and d.output is Output.NOTHING
    assert "LOITER" in d.reason and d.transitions[-1].target is State.PASSIVE
    # The vehicle accepts commands again (the pilot switched back): the daemon stays passive on its own.
    d, _ = run(sup, 10.2, 13.0)
    assert d.state is State.PASSIVE
    assert sup.request(13.0, "engage").ok  # an operator may take it again


def test_engage_is_refused_while_the_vehicle_refuses_commands():
    sup = Supervisor(CFG)
    run(sup, 0.0, 1.0, vehicle_refuses="disarmed")
    reply = sup.request(1.0, "engage")
    assert not reply.ok and "disarmed" in reply.message


def test_a_lost_link_holds_and_resumes_after_the_holdoff():
    sup = engaged(10.0)
    d = sup.step(10.1, good(10.1, link_lost="vehicle link lost: no heartbeat for 1.6 s",
                            vehicle_refuses="stale"))
    assert d.state is State.HOLD and Fault.LINK_LOST.value in d.faults  # not PASSIVE: nothing new is known
    d, _ = run(sup, 10.2, 10.2 + CFG.holdoff_ms / 1000.0 + 0.1)
    assert d.state is State.ENGAGED


def test_a_refusal_during_landing_does_not_end_the_landing():
    sup = engaged(10.0)
    assert sup.request(10.0, "land").ok
    d = sup.step(10.1, good(10.1, vehicle_refuses="mode LAND"))
    assert d.state is State.LANDING
    d = sup.step(12.0, good(12.0, vehicle_refuses="mode LAND", landed=True))
    assert d.state is State.PASSIVE and d.reason == "landed"
