"""Controller C against hand-worked cases and its symmetry properties."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from follower.core.controller import A_MAX, V_MAX, W_MAX, control
from follower.core.types import CONTROL_FIELDS


def ctl(x, y, z, theta, vx=0.0, vy=0.0, **kw):
    return dict(zip(CONTROL_FIELDS, control([x, y, z, theta], [vx, vy], **kw)))


def test_user_straight_ahead_at_distance_gives_zero_command():
    u = ctl(1.5, 0.0, 0.0, 0.0)
    assert u == pytest.approx({"ax": 0.0, "ay": 0.0, "vz": 0.0, "wz": 0.0}, abs=1e-12)


def test_user_far_away_saturates_speed_and_acceleration():
    # From rest the drone accelerates at the limit towards the user.
    assert ctl(10.0, 0.0, 0.0, 0.0)["ax"] == pytest.approx(A_MAX)
    # Already at v_max towards them, it does not accelerate further: the desired speed is clipped.
    assert ctl(10.0, 0.0, 0.0, 0.0, vx=V_MAX)["ax"] == pytest.approx(0.0, abs=1e-12)
    # The clip is by the norm: diagonally far, the desired velocity is v_max along the diagonal.
    v = V_MAX / math.sqrt(2)
    u = ctl(10.0 + 1.5, 10.0, 0.0, 0.0, vx=v, vy=v)  # target point (10, 10)
    assert (u["ax"], u["ay"]) == pytest.approx((0.0, 0.0), abs=1e-6)


def test_user_too_close_backs_off():
    u = ctl(0.8, 0.0, 0.0, 0.0)
    assert u["ax"] == pytest.approx(-A_MAX)  # (0.8 - 1.5) / eta / tau = -1.4, clipped
    assert ctl(1.3, 0.0, 0.0, 0.0)["ax"] == pytest.approx((1.3 - 1.5) / 1.0 / 0.5)
    assert u["ax"] < 0


def test_user_to_the_left_turns_counter_clockwise():
    u = ctl(1.5, 0.5, 0.0, 0.0)
    assert u["wz"] == pytest.approx(math.atan2(0.5, 1.5) / 0.5)
    assert u["wz"] > 0
    assert ctl(1.5, -0.5, 0.0, 0.0)["wz"] < 0
    # Far to the side the yaw rate saturates.
    assert ctl(0.1, 3.0, 0.0, 0.0)["wz"] == pytest.approx(W_MAX)


def test_user_turned_moves_drone_sideways_around_them():
    # Head yawed counter-clockwise (theta > 0): the point in front of the face is to the drone's right.
    theta = 0.5
    u = ctl(1.5, 0.0, 0.0, theta)
    target_y = -1.5 * math.sin(theta)
    assert u["ay"] == pytest.approx(max(target_y / 1.0 / 0.5, -A_MAX))
    assert u["ay"] < 0
    assert u["ax"] > 0  # and closer, since the circle around the head curves towards it
    assert u["wz"] == pytest.approx(0.0)  # still facing the head, which is straight ahead
    assert ctl(1.5, 0.0, 0.0, -theta)["ay"] > 0


def test_climb_rate_follows_head_height_and_is_not_clipped():
    assert ctl(1.5, 0.0, 0.3, 0.0)["vz"] == pytest.approx(0.3)
    assert ctl(1.5, 0.0, -5.0, 0.0)["vz"] == pytest.approx(-5.0)


def test_delay_anticipates_motion():
    # Moving towards the user at 1 m/s with 0.5 s latency: it will be 0.5 m too close, so it brakes.
    assert ctl(1.5, 0.0, 0.0, 0.0, vx=1.0, delay=0.5)["ax"] == pytest.approx(-A_MAX)
    assert ctl(1.5, 0.0, 0.0, 0.0, vx=1.0, delay=0.0)["ax"] == pytest.approx(-A_MAX)
    assert ctl(1.5, 0.0, 0.0, 0.0, vx=0.2, delay=0.5)["ax"] == pytest.approx((-0.1 - 0.2) / 0.5)


def test_parameters_change_the_result():
    assert ctl(2.0, 0.0, 0.0, 0.0, distance=2.0)["ax"] == pytest.approx(0.0)
    assert ctl(2.0, 0.0, 0.0, 0.0, a_max=0.1)["ax"] == pytest.approx(0.1)
    assert ctl(1.5, 0.5, 0.0, 0.0, w_max=0.1)["wz"] == pytest.approx(0.1)


def test_bad_shapes_and_parameters_are_refused():
    with pytest.raises(ValueError, match="pose"):
        control(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="velocity"):
        control(np.zeros(4), np.zeros(3))
    with pytest.raises(ValueError, match="tau"):
        control(np.zeros(4), np.zeros(2), tau=0.0)


def _random_inputs(n, seed=0):
    rng = np.random.default_rng(seed)
    pose = np.column_stack(
        [rng.uniform(-1, 6, n), rng.uniform(-4, 4, n), rng.uniform(-1, 1, n), rng.uniform(-np.pi, np.pi, n)]
    )
    velocity = rng.uniform(-2, 2, (n, 2))
    return pose, velocity


def test_vectorised_equals_scalar():
    pose, velocity = _random_inputs(500)
    batch = control(pose, velocity)
    assert batch.shape == (500, 4)
    rows = np.array([control(p, v) for p, v in zip(pose, velocity)])
    np.testing.assert_array_equal(batch, rows)
    # Leading dimensions broadcast: one velocity for a (5, 100) grid of poses.
    grid = control(pose.reshape(5, 100, 4), velocity[0])
    assert grid.shape == (5, 100, 4)
    np.testing.assert_array_equal(grid[1, 3], control(pose[103], velocity[0]))


def test_mirror_symmetry_negates_ay_and_wz():
    pose, velocity = _random_inputs(2000, seed=1)
    mirrored_pose = pose * np.array([1, -1, 1, -1])
    mirrored_velocity = velocity * np.array([1, -1])
    u = control(pose, velocity)
    m = control(mirrored_pose, mirrored_velocity)
    np.testing.assert_allclose(m, u * np.array([1, -1, 1, -1]), atol=1e-12)


finite = st.floats(-20, 20, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(arrays(np.float64, 4, elements=finite), arrays(np.float64, 2, elements=finite))
def test_outputs_are_finite_and_within_limits(pose, velocity):
    ax, ay, vz, wz = control(pose, velocity)
    assert abs(ax) <= A_MAX and abs(ay) <= A_MAX and abs(wz) <= W_MAX
    assert np.isfinite(vz) and vz == pytest.approx(pose[2])
