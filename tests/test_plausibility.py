"""Odometry plausibility (follower.core.plausibility) and the supervisor's fault for it."""

from __future__ import annotations

import pytest

from follower.config import SupervisorSection
from follower.core.plausibility import REANCHOR_S, OdometryCheck, OdometryLimits
from follower.core.supervisor import Fault, Output, State, Supervisor, TickInputs

DT = 1.0 / 30.0


def flying(check: OdometryCheck, seconds: float = 1.0, v=(0.5, 0.0, 0.0), t0: float = 0.0):
    """Feed a steady flight at velocity v; every sample must pass. Returns (time, position) of the last."""
    p = [0.0, 0.0, 1.2]
    t = t0
    for _ in range(int(seconds / DT)):
        t += DT
        p = [p[i] + v[i] * DT for i in range(3)]
        assert check.check(t, p, v) is None
    return t, p


@pytest.mark.parametrize("velocity, words", [
    ((1e30, 0.0, 0.0), "speed 1e+30 m/s beyond 10"),
    ((40.0, 0.0, 0.0), "speed 40 m/s beyond 10"),
    ((0.0, 0.0, float("nan")), "not finite"),
])
def test_absurd_speeds_are_implausible_even_first(velocity, words):
    check = OdometryCheck()
    assert words in check.check(0.0, (0.0, 0.0, 1.0), velocity)
    assert check.implausible == 1


def test_a_steady_flight_passes_and_a_jump_in_velocity_or_position_does_not():
    check = OdometryCheck(OdometryLimits(max_speed=10.0, max_acceleration=20.0, max_jump=1.0))
    t, p = flying(check)
    # 9 m/s (under the speed limit) one sample after 0.5 m/s: 255 m/s^2.
    assert "velocity changed by 8.5 m/s in 33 ms" in check.check(t + DT, p, (9.0, 0.0, 0.0))
    # Position 1.5 m away from where the velocity puts it.
    assert "position jumped 1.5" in check.check(t + DT, (p[0] + 0.5 * DT + 1.5, p[1], p[2]), (0.5, 0.0, 0.0))
    # The next genuine sample is judged against the last plausible one, and passes.
    assert check.check(t + 2 * DT, (p[0] + 1.0 * DT, p[1], p[2]), (0.5, 0.0, 0.0)) is None
    assert check.implausible == 2


def test_a_hard_but_possible_manoeuvre_passes():
    check = OdometryCheck()
    t, p = flying(check)
    v = 0.5
    for _ in range(15):  # 15 m/s^2 for half a second
        t += DT
        v += 15.0 * DT
        p = [p[0] + v * DT, p[1], p[2]]
        assert check.check(t, p, (v, 0.0, 0.0)) is None


def test_after_a_long_gap_the_check_starts_afresh():
    check = OdometryCheck()
    t, p = flying(check)
    assert check.check(t + REANCHOR_S + 0.1, (p[0] + 5.0, p[1], p[2]), (3.0, 0.0, 0.0)) is None


def test_an_implausible_sample_holds_the_supervisor_within_one_tick():
    sup = Supervisor(SupervisorSection(holdoff_ms=0.0))
    fine = TickInputs(frame_time=0.0, odometry_time=0.0)
    sup.step(0.0, fine)
    assert sup.request(0.0, "engage").ok and sup.state is State.ENGAGED
    reason = "odometry speed 40 m/s beyond 10 m/s"
    d = sup.step(0.033, TickInputs(frame_time=0.033, odometry_time=0.033, odometry_implausible=reason))
    assert d.state is State.HOLD and d.output is Output.HOVER and not d.fly
    assert d.faults == (Fault.ODOMETRY_IMPLAUSIBLE.value,) and reason in d.reason
    assert not sup.request(0.04, "engage").ok  # refused while it lasts
