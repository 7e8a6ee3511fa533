"""The safety fence keeps a double-integrator drone inside the box, whatever it is commanded."""

import math

import numpy as np
import pytest
from pydantic import ValidationError

from follower.core.fence import Fence, clamp

DT = 1.0 / 30.0


def body_to_world(a, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * a[0] - s * a[1], s * a[0] + c * a[1]])


def excursion(p, fence):
    """How far outside the box a position is (negative or 0 inside)."""
    return max(
        max(lo - x, x - hi) for x, (lo, hi) in zip(p, (fence.x, fence.y, fence.z))
    )


def fly(rng, fence, steps=100):
    """One random start that can still stop, then adversarial commands; returns the worst excursion."""
    while True:
        p = np.array([rng.uniform(*fence.x), rng.uniform(*fence.y), rng.uniform(*fence.z)])
        v = np.zeros(3)
        v[:2] = rng.uniform(-1.5, 1.5, 2)
        # Keep starts from which braking at a_brake still stops inside (others cannot be saved).
        stop = p[:2] + v[:2] * np.abs(v[:2]) / (2 * fence.a_brake)
        if all(lo <= s <= hi for s, (lo, hi) in zip(stop, (fence.x, fence.y))):
            break
    yaw = rng.uniform(-math.pi, math.pi)
    worst = excursion(p, fence)
    for k in range(steps):
        if k % 20 == 0:  # a new adversary: full push in a random direction, climb or dive, spin
            heading = rng.uniform(-math.pi, math.pi)
            push = rng.uniform(1.0, 10.0)
            climb = rng.choice([-5.0, 5.0])
            spin = rng.uniform(-5.0, 5.0)
        u = np.array([push * math.cos(heading), push * math.sin(heading), climb, spin])
        a = clamp(u, p, v, yaw, fence)
        assert abs(a[3]) <= fence.wz_max and abs(a[2]) <= fence.vz_max
        v[:2] += body_to_world(a, yaw) * DT
        v[2] = a[2]
        p = p + v * DT
        yaw += a[3] * DT
        worst = max(worst, excursion(p, fence))
    return worst


def test_double_integrator_stays_inside_for_thousands_of_random_starts():
    rng = np.random.default_rng(2019)
    fence = Fence()
    worst = max(fly(rng, fence) for _ in range(2000))
    assert worst <= 1e-9, f"left the box by {worst:.3f} m"


def test_small_arena_and_other_gains_stay_inside_too():
    rng = np.random.default_rng(7)
    fence = Fence(x=(0.0, 1.5), y=(-0.5, 0.5), z=(0.8, 1.2), eta=0.5, tau=0.3, delay=0.0, a_max=2.0, a_brake=1.5)
    worst = max(fly(rng, fence) for _ in range(300))
    assert worst <= 1e-9


def test_far_from_walls_a_gentle_command_passes_unchanged():
    u = np.array([0.5, -0.3, 0.2, 0.4])
    np.testing.assert_allclose(clamp(u, (0.0, 0.0, 1.25), (0.0, 0.0), 0.7), u, atol=1e-12)


def test_braking_near_a_wall_in_the_yaw_frame():
    # Facing +y (yaw 90 deg), 0.2 m from the +y wall, pushing forward: forward acceleration is cut
    # to braking, and the sideways component (world x) is untouched.
    u = np.array([1.0, 0.3, 0.0, 0.0])
    a = clamp(u, (0.0, 2.2, 1.2), (0.0, 0.5), math.pi / 2)
    assert a[0] < 0  # brake: forward is +y
    assert a[1] == pytest.approx(0.3)


def test_climb_limited_under_ceiling_and_descent_over_floor():
    fence = Fence()
    assert clamp([0, 0, 1.0, 0], (0, 0, 1.9), (0, 0), 0.0, fence)[2] == pytest.approx(0.1)
    assert clamp([0, 0, -1.0, 0], (0, 0, 0.6), (0, 0), 0.0, fence)[2] == pytest.approx(-0.1)
    assert clamp([0, 0, 5.0, 0], (0, 0, 1.0), (0, 0), 0.0, fence)[2] == pytest.approx(fence.vz_max)
    # Above the ceiling (inside the margin) it descends.
    assert clamp([0, 0, 0.0, 0], (0, 0, 2.2), (0, 0), 0.0, fence)[2] < 0


def test_outside_the_box_but_inside_the_margin_pushes_back_in():
    a = clamp([0, 0, 0, 0], (2.7, 0.0, 1.2), (0.0, 0.0), 0.0)
    assert a[0] < 0


@pytest.mark.parametrize(
    "position",
    [(3.0, 0.0, 1.2), (0.0, -2.95, 1.2), (0.0, 0.0, 2.6), (0.0, 0.0, -0.1), (-10.0, 10.0, 1.0)],
)
def test_outside_the_margin_hovers(position):
    a = clamp([1.0, 1.0, 1.0, 1.0], position, (0.3, 0.3), 0.0)
    np.testing.assert_array_equal(a, np.zeros(4))


@pytest.mark.parametrize(
    "position, velocity, yaw",
    [(None, (0, 0), 0.0), ((0, 0, 1), None, 0.0), ((0, 0, 1), (0, 0), None), ((np.nan, 0, 1), (0, 0), 0.0),
     ((0, 0, 1), (0, np.inf), 0.0), ((0, 0, 1), (0, 0), np.nan)],
)
def test_unknown_state_hovers(position, velocity, yaw):
    np.testing.assert_array_equal(clamp([1.0, 1.0, 1.0, 1.0], position, velocity, yaw), np.zeros(4))


def test_non_finite_command_hovers():
    np.testing.assert_array_equal(clamp([np.nan, 0, 0, 0], (0, 0, 1), (0, 0), 0.0), np.zeros(4))


def test_bad_fence_descriptions_are_refused():
    with pytest.raises(ValidationError, match="low < high"):
        Fence(x=(1.0, -1.0))
    with pytest.raises(ValidationError, match="a_brake"):
        Fence(a_max=0.5, a_brake=0.8)
    with pytest.raises(ValidationError):
        Fence(margin=-0.1)
    with pytest.raises(ValidationError):
        Fence(hello=1)
