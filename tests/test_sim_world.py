"""The session world without pixels: lighting schedule and the acquisition controller C_acq."""

from __future__ import annotations

import math

import numpy as np
import pytest

from follower.sim.acquire import session_seed
from follower.core.camera import project
from follower.sim.state import head_centre
from follower.sim.world import ACQ_FENCE, LightingSchedule, World

DT = 1.0 / 30.0


def test_lights_toggle_move_and_go_dark_sometimes_but_never_all_off():
    ls = LightingSchedule(np.random.default_rng(0))
    codes, spots = [], []
    for _ in range(int(600 / DT)):
        ls.step(DT)
        codes.append(ls.code)
        spots.append(np.array(ls.lighting.spot_pos))
    codes = np.array(codes)
    lit = codes & 15
    assert np.all(lit > 0)  # at least one lamp on
    for bit, lo, hi in ((1, 0.6, 0.95), (2, 0.6, 0.95), (4, 0.4, 0.8), (8, 0.4, 0.8)):
        assert lo < np.mean(codes & bit > 0) < hi
    dark = codes & 16 > 0
    assert 0.01 < dark.mean() < 0.12
    assert np.count_nonzero(dark[1:] & ~dark[:-1]) >= 5  # several separate spells
    moved = np.linalg.norm(np.diff(np.array(spots), axis=0), axis=2).sum(axis=0)
    assert np.all(moved > 10.0)  # metres travelled by each spot


def test_acquisition_keeps_the_user_in_view_at_a_varying_distance_inside_the_fence():
    world = World(session_seed(5, 1), n_bystanders=0)
    dist, set_dist, inside, pos = [], [], [], []
    for _ in range(int(120 / DT)):
        p = world.pose()
        dist.append(math.hypot(p[0], p[1]))
        set_dist.append(world.acq.distance)
        inside.append(project(p[:3]) is not None and 0 <= project(p[:3])[0] < 108 and 0 <= project(p[:3])[1] < 60)
        pos.append(world.drone.state.position.copy())
        world.step(world.acq_control(DT), DT)
    dist, set_dist, pos = np.array(dist), np.array(set_dist), np.array(pos)
    assert np.mean(inside) > 0.85
    assert set_dist.min() >= 1.0 and set_dist.max() <= 2.0 and np.ptp(set_dist) > 0.4
    assert 0.9 < np.median(dist) < 1.9 and np.percentile(dist, 5) > 0.5
    assert np.corrcoef(dist, set_dist)[0, 1] > 0.3  # it flies the distance it means to
    for i, (lo, hi) in enumerate((ACQ_FENCE.x, ACQ_FENCE.y, ACQ_FENCE.z)):
        assert lo - 0.3 <= pos[:, i].min() and pos[:, i].max() <= hi + 0.3
    # Height: the drone follows the head, so its height tracks head height (crouches included).
    head_z = head_centre(world.look, world.person.state)[2]
    assert abs(pos[-1, 2] - head_z) < 0.8


def test_world_is_deterministic_per_session_seed():
    def run(ss):
        w = World(ss)
        out = []
        for _ in range(300):
            out.append(w.pose())
            w.step(w.acq_control(DT), DT)
        return np.array(out)

    assert np.array_equal(run(session_seed(1, 0)), run(session_seed(1, 0)))
    assert not np.array_equal(run(session_seed(1, 0)), run(session_seed(1, 1)))


def fly_acquisition(index: int, params, measure) -> tuple[np.ndarray, World]:
    """A minute of the acquisition controller flying session `index` of seed 5, without bystanders:
    `measure(pose)` of every frame, and the world at the end."""
    world = World(session_seed(5, index), n_bystanders=0, acquisition=params)
    out = []
    for _ in range(int(60 / DT)):
        out.append(measure(world.pose()))
        world.step(world.acq_control(DT), DT)
    return np.array(out), world


def test_a_wider_standoff_range_puts_the_user_farther_away():
    from dataclasses import replace

    from follower.sim.world import AcqParams

    def distances(params):
        out, world = fly_acquisition(1, params, lambda p: math.hypot(p[0], p[1]))
        return out, world.acq.distance

    near, _ = distances(AcqParams())
    far, last = distances(replace(AcqParams(), distance=(2.5, 3.0)))
    assert 2.5 <= last <= 3.0
    assert np.median(far) > np.median(near) + 0.7 and np.percentile(far, 90) > 2.4


def test_look_away_spells_turn_the_camera_off_the_user_and_back():
    from dataclasses import replace

    from follower.sim.world import AcqParams

    def bearings(params):
        return fly_acquisition(2, params, lambda p: abs(math.degrees(math.atan2(p[1], p[0]))))[0]

    plain, away = bearings(AcqParams()), bearings(replace(AcqParams(), look_away=6.0))
    # six spells a minute of 1.5-4 s, turning 60-180 degrees: the room alone for a good part of the
    # minute (without spells only the user's quickest moves leave the head that far out), and the user
    # back in view between the spells
    assert np.mean(away > 60) > np.mean(plain > 60) + 0.1 and np.mean(away < 40) > 0.5
    assert np.array_equal(bearings(replace(AcqParams(), look_away=0.0)), plain)
    from follower.sim.acquire import AcquireConfig

    with pytest.raises(ValueError, match="look_away must be in"):
        AcquireConfig(look_away=31.0)


def test_a_user_who_turns_their_back_is_flown_around_not_through():
    from follower.sim.drone import Drone, DroneParams
    from follower.sim.world import AcqParams, AcquisitionController

    # The user faces +x; the drone starts 1.3 m behind them, so its standoff point is straight through
    # their head. It must get there around them, never nearer than keep_out.
    head = np.array([0.0, 0.0, 1.6])
    ctl = AcquisitionController(np.random.default_rng(0))
    drone = Drone(np.random.default_rng(1), DroneParams(), position=(-1.3, 0.05, 1.6), yaw=0.0)
    ranges = []
    for _ in range(int(8 / DT)):
        drone.step(ctl.control(drone.state, head, np.zeros(2), 0.0, DT), DT)
        ranges.append(math.hypot(*(drone.state.position[:2] - head[:2])))
    assert min(ranges) >= AcqParams.keep_out
    x, y = drone.state.position[:2]
    assert x > 0.8 and abs(y) < 0.5  # in front of the face


def test_go_around_limits_only_the_approach_it_cannot_stop_from():
    from follower.sim.world import go_around

    rel = np.array([1.0, 0.0])  # the drone 1 m from the head along +x
    slow = np.array([-0.5, 0.2])  # closing at 0.5 m/s: it can stop in time
    assert np.array_equal(go_around(slow, np.zeros(2), rel, 0.5, 2.0), slow)
    fast = np.array([-3.0, 0.1])  # closing at 3 m/s, leaning to +y
    v = go_around(fast, np.zeros(2), rel, 0.5, 2.0)
    assert -v[0] == pytest.approx(math.sqrt(2 * 2.0 * 0.5))  # closes at the braking limit
    assert v[1] > 0.1  # and the rest of the approach goes around, on the side it leaned to
    # closing is relative to the head: a head walking away at 3 m/s is followed as fast
    assert np.array_equal(go_around(fast, np.array([-3.0, 0.0]), rel, 0.5, 2.0), fast)


def _dark_spells(conditions, seconds: float = 600.0):
    """Per frame: dark or not, and the light level during the spells, for a lighting schedule."""
    ls = LightingSchedule(np.random.default_rng(3), conditions)
    dark, level = [], []
    for _ in range(int(seconds / DT)):
        ls.step(DT)
        dark.append(ls.lighting.dark)
        level.append(ls.lighting.dark_level)
    return np.array(dark), np.array(level)


def test_dark_conditions_make_spells_longer_more_frequent_and_deeper():
    from follower.sim.world import Conditions

    plain_dark, plain_level = _dark_spells(Conditions())
    dark, level = _dark_spells(Conditions(dark_gap_s=12.0, dark_seconds=(3.0, 8.0), dark_level=(0.01, 0.03)))
    assert np.all(plain_level == 0.04)  # the default level: no draw
    assert dark.mean() > 3 * plain_dark.mean() and 0.2 < dark.mean() < 0.5
    starts = np.flatnonzero(dark[1:] & ~dark[:-1])
    ends = np.flatnonzero(~dark[1:] & dark[:-1])
    lengths = (ends[: len(starts)] - starts[: len(ends)]) * DT
    assert lengths.min() >= 3.0 - 2 * DT and lengths.max() <= 8.0 + 2 * DT
    spell_levels = np.unique(level[dark])
    assert len(spell_levels) >= 5 and 0.01 <= spell_levels.min() and spell_levels.max() <= 0.03
    for bad in (dict(dark_gap_s=0.0), dict(dark_seconds=(4.0, 1.0)), dict(dark_level=(0.0, 0.04)),
                dict(bystanders=(2, 4)), dict(crowd_behind=1.5)):
        with pytest.raises(ValueError):
            Conditions(**bad)


def test_the_default_conditions_draw_what_the_world_drew_before_they_existed():
    # Files made before follower.sim.world.Conditions existed must be made again byte for byte: with
    # the defaults, no condition draws from the generators.
    from follower.sim.world import Conditions

    a = LightingSchedule(np.random.default_rng(7))
    b = LightingSchedule(np.random.default_rng(7), Conditions())
    for _ in range(3000):
        a.step(DT)
        b.step(DT)
    assert a.code == b.code and a.rng.random() == b.rng.random()
    w1, w2 = World(session_seed(4, 2)), World(session_seed(4, 2), conditions=Conditions())
    assert [(m.state.x, m.state.y) for _, m in w1.bystanders] == [(m.state.x, m.state.y) for _, m in w2.bystanders]


def test_a_crowd_behind_the_user_starts_in_the_cameras_view():
    from follower.sim.state import relative_pose
    from follower.sim.world import Conditions

    in_view = []
    for i in range(20):
        w = World(session_seed(8, i), conditions=Conditions(bystanders=(3, 3), crowd_behind=1.0))
        assert len(w.bystanders) >= 2  # the room may not fit the third
        cam = w.drone.camera()
        d_target = math.hypot(w.person.pos[0] - cam.x, w.person.pos[1] - cam.y)
        for look, m in w.bystanders:
            p = relative_pose(look, m.state, cam)
            assert math.hypot(p[0], p[1]) > d_target + 1.0  # behind the user, as seen from the drone
            in_view.append(abs(math.degrees(math.atan2(p[1], p[0]))) < 40)
    assert np.mean(in_view) > 0.9
