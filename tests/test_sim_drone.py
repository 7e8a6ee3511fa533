"""The autopilot-level drone: latency, first-order responses, drag, odometry at about 5 Hz."""

from __future__ import annotations

import math

import numpy as np

from follower.core.types import Control
from follower.core.motion import GRAVITY as G
from follower.sim.drone import Drone, DroneParams

DT = 1.0 / 30.0
QUIET = DroneParams(gust_std=0.0, yaw_noise=0.0, z_noise=0.0)


def fly(drone: Drone, u, seconds: float) -> list:
    out = []
    for _ in range(int(round(seconds / DT))):
        drone.step(u, DT)
        out.append(drone.state.copy())
    return out


def test_tilt_follows_the_command_after_the_latency():
    d = Drone(np.random.default_rng(0), QUIET)
    states = fly(d, (1.0, 0.0, 0.0, 0.0), 2.0)
    tilt = np.array([s.tilt[0] for s in states])
    t = np.array([s.t for s in states])
    target = math.atan(1.0 / G)
    assert np.all(tilt[t < QUIET.latency - 1e-9] == 0.0)
    # First order: about 63% of the way one time constant after the latency.
    i = int(np.argmin(np.abs(t - (QUIET.latency + QUIET.tau_tilt))))
    assert 0.5 * target < tilt[i] < 0.75 * target
    assert abs(tilt[-1] - target) < 1e-3 * target


def test_acceleration_and_drag_give_the_terminal_speed():
    d = Drone(np.random.default_rng(0), QUIET, yaw=math.pi / 2)
    fly(d, (0.5, 0.0, 0.0, 0.0), 20.0)
    # Forward in the yaw frame is +y in the world; terminal speed a / drag.
    assert abs(d.velocity_yaw()[0] - 0.5 / QUIET.drag) < 0.01
    assert abs(d.state.velocity[1] - 0.5 / QUIET.drag) < 0.01
    assert abs(d.state.velocity[0]) < 1e-6


def test_tilt_is_limited():
    d = Drone(np.random.default_rng(0), QUIET)
    fly(d, (20.0, -20.0, 0.0, 0.0), 2.0)
    assert np.allclose(np.abs(d.state.tilt), QUIET.max_tilt, atol=1e-4)


def test_climb_and_yaw_rates_are_first_order_and_limited():
    d = Drone(np.random.default_rng(0), QUIET)
    fly(d, Control(0.0, 0.0, 0.5, 1.0), 3.0)
    assert abs(d.state.velocity[2] - 0.5) < 1e-3
    assert abs(d.state.wz - 1.0) < 1e-3
    z0 = d.state.position[2]
    fly(d, (0.0, 0.0, 5.0, 9.0), 3.0)
    assert abs(d.state.velocity[2] - QUIET.vz_max) < 1e-3
    assert abs(d.state.wz - QUIET.wz_max) < 1e-3
    assert d.state.position[2] > z0 + 2.0
    assert -math.pi <= d.state.yaw < math.pi


def test_non_finite_command_is_hover():
    d = Drone(np.random.default_rng(0), QUIET)
    fly(d, (math.nan, 0.0, math.inf, 0.0), 1.0)
    assert np.allclose(d.state.velocity, 0.0)


def test_process_noise_moves_a_hovering_drone_a_little():
    drifts = []
    for seed in range(6):
        d = Drone(np.random.default_rng(seed))
        fly(d, (0.0, 0.0, 0.0, 0.0), 10.0)
        drifts.append(np.hypot(*d.state.position[:2]))
    assert 0.05 < np.median(drifts) < 1.0  # nobody corrects it: a slow random drift


def test_odometry_about_5_hz_held_noisy_and_biased():
    d = Drone(np.random.default_rng(2))
    readings, truth, stamps = [], [], []
    for k in range(int(30 / DT)):
        d.step((0.6 * math.sin(0.5 * k * DT), 0.4, 0.0, 0.0), DT)
        readings.append(d.odometry())
        truth.append(d.velocity_yaw())
        stamps.append(d.odometry_time)
    readings, truth = np.array(readings), np.array(truth)
    changes = np.count_nonzero(np.any(np.diff(readings, axis=0) != 0, axis=1))
    assert 140 <= changes <= 160  # 30 s at about 5 Hz
    rate = len(set(stamps)) / 30.0
    assert 4.5 < rate < 5.5
    err = readings - truth
    assert 0.02 < np.abs(err).mean() < 0.3  # noisy, but it measures the velocity
    assert np.corrcoef(readings[:, 0], truth[:, 0])[0, 1] > 0.9


def test_same_seed_same_flight():
    def run(seed):
        d = Drone(np.random.default_rng(seed))
        return np.array([np.r_[s.position, s.velocity, s.yaw] for s in fly(d, (0.3, -0.2, 0.1, 0.5), 5.0)])

    assert np.array_equal(run(4), run(4))
    assert not np.array_equal(run(4), run(5))
