"""Person looks and motion: ranges, room bounds, caution at the start, variety, the nearest-person rule."""

from __future__ import annotations

import math

import numpy as np

from follower.sim.person import (
    AGGRESSIVE,
    HEADWEAR,
    ROOM_LIMIT,
    PersonMotion,
    nearest_first,
    place_bystanders,
    sample_look,
)
from follower.sim.acquire import session_seed
from follower.sim.scene import HAIR_STYLES, PATTERNS, draw_style, pattern_texture
from follower.sim.state import PersonState
from follower.sim.world import World

DT = 1.0 / 30.0


def test_looks_cover_the_ranges():
    rng = np.random.default_rng(0)
    looks = [sample_look(rng) for _ in range(400)]
    heights = np.array([lk.height for lk in looks])
    assert heights.min() >= 1.55 and heights.max() <= 1.97
    assert heights.max() - heights.min() > 0.35
    assert {lk.headwear for lk in looks} == set(HEADWEAR)
    # Skin and hair are continuous: hundreds of distinct tones, light to dark.
    for attr in ("skin", "hair"):
        lum = np.array([np.mean(getattr(lk, attr)) for lk in looks])
        assert len(set(np.round(lum, 3))) > 250 and lum.max() - lum.min() > 0.5, attr
    caps = [lk.headwear_color for lk in looks if lk.headwear == "cap"]
    assert 0.2 < np.mean([max(c) < 0.1 for c in caps]) < 0.8  # black caps and coloured ones
    for lk in looks:
        for rgb in (lk.skin, lk.hair, lk.shirt, lk.trousers, lk.headwear_color):
            assert all(0.0 <= c <= 1.0 for c in rgb)
    assert len({lk.shirt for lk in looks}) == len(looks)


def test_styles_vary_head_build_hair_accessories_and_patterns():
    rng = np.random.default_rng(1)
    styles = [draw_style(rng, ((0.1, 0.1, 0.1),)) for _ in range(600)]
    heads = np.array([st["head"] for st in styles])
    assert np.all(heads.max(axis=0) / heads.min(axis=0) > 1.25)  # head size and shape, continuous
    assert {st["hair"] for st in styles} == set(HAIR_STYLES)
    assert {st["top_pattern"]["kind"] for st in styles} == set(PATTERNS)
    for key in ("scarf", "straps", "headphones", "jacket"):
        share = np.mean([st[key] is not None for st in styles])
        assert 0.02 < share < 0.5, key
    assert {st["glasses"] for st in styles} == {"", "clear", "sun"}


def test_pattern_textures():
    base = (0.2, 0.4, 0.6)
    solid = pattern_texture(base, {"kind": "solid", "period": 8, "phase": 0, "duty": 0.5, "accent": 0.45, "seed": 0})
    assert np.all(solid == solid[0, 0]) and np.allclose(solid[0, 0] / 255.0, base, atol=0.01)
    stripes = pattern_texture(base, {"kind": "hstripes", "period": 8, "phase": 0, "duty": 0.5, "accent": (1.0, 1.0, 0.0), "seed": 0})
    assert np.all(stripes[:4] == stripes[0, 0]) and np.all(stripes[4:8] != stripes[0, 0])  # period 8, duty 0.5
    assert np.all(stripes[:, 0] == stripes[:, 17])  # constant along each row
    for kind in PATTERNS[1:]:
        img = pattern_texture(base, {"kind": kind, "period": 6, "phase": 2, "duty": 0.4, "accent": 1.7, "seed": 3})
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and len(np.unique(img.reshape(-1, 3), axis=0)) == 2, kind


def test_heads_nod_and_tilt_smoothly_within_limits():
    m, _ = _run(4, 120.0)
    pitch, roll = [], []
    for _ in range(int(60 / DT)):
        s = m.step(DT)
        pitch.append(s.head_pitch)
        roll.append(s.head_roll)
    pitch, roll = np.array(pitch), np.array(roll)
    assert np.abs(pitch).max() <= 0.6 and np.abs(roll).max() <= 0.2
    assert pitch.std() > 0.03 and roll.std() > 0.01
    assert np.abs(np.diff(pitch)).max() < 0.06 and np.abs(np.diff(roll)).max() < 0.06  # no jumps at 30 Hz


def _run(seed: int, seconds: float) -> tuple[PersonMotion, np.ndarray]:
    m = PersonMotion(np.random.default_rng(seed), x=3.5, y=-3.5, yaw=-0.7)
    states = []
    for _ in range(int(seconds / DT)):
        s = m.step(DT)
        states.append((s.x, s.y, s.body_yaw, s.head_yaw, s.crouch, t := m.t))
    return m, np.array(states)


def test_motion_stays_inside_the_room_and_is_smooth():
    for seed in range(4):
        m, s = _run(seed, 300.0)
        assert np.abs(s[:, :2]).max() <= ROOM_LIMIT + 1e-9
        speed = np.hypot(*np.diff(s[:, :2], axis=0).T) / DT
        assert speed.max() < 2.6  # a dash, not a teleport
        assert 0.0 <= s[:, 4].min() and s[:, 4].max() <= 1.0
        neck = np.abs(np.angle(np.exp(1j * (s[:, 3] - s[:, 2]))))
        assert neck.max() < 1.4 and neck.mean() > 0.05  # the head turns relative to the body


def test_all_activities_occur_and_aggressive_ones_wait_for_confidence():
    seen = set()
    for seed in range(4):
        m, s = _run(seed, 300.0)
        seen |= set(m.history)
        # Cautious start: nothing aggressive in the first 15 s, and slower than later.
        m2 = PersonMotion(np.random.default_rng(seed))
        early = []
        while m2.t < 15.0:
            m2.step(DT)
            early.append(m2.activity)
        assert not AGGRESSIVE & set(early)
        speed = np.hypot(*np.diff(s[:, :2], axis=0).T) / DT
        first, later = speed[: int(15 / DT)], speed[int(60 / DT) :]
        assert first.max() < later.max()
    assert {"walk", "turn", "sidestep", "crouch", "stand", "quick_turn", "dash"} <= seen
    crouched = max(_run(s, 300.0)[1][:, 4].max() for s in range(2))
    assert crouched > 0.3


def test_same_seed_same_motion():
    _, a = _run(7, 30.0)
    _, b = _run(7, 30.0)
    _, c = _run(8, 30.0)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_nearest_first_drops_anyone_nearer_than_the_target():
    look = sample_look(np.random.default_rng(0))
    target = (look, PersonState(2.0, 0.0, 0.0, 0.0))
    near = (look, PersonState(1.0, 0.0, 0.0, 0.0))
    tie = (look, PersonState(0.0, 2.1, 0.0, 0.0))
    far = (look, PersonState(-3.0, 0.0, 0.0, 0.0))
    people = nearest_first(target, [near, far, tie], (0.0, 0.0))
    assert people == (target, far)


def test_bystanders_are_placed_beyond_the_target():
    rng = np.random.default_rng(1)
    spots = place_bystanders(rng, 3, (0.0, 0.0), (1.5, 0.0))
    assert len(spots) == 3
    for x, y in spots:
        assert math.hypot(x - 1.5, y) >= 1.5 + 1.2
        assert max(abs(x), abs(y)) <= ROOM_LIMIT


def test_target_is_the_nearest_person_throughout_a_session():
    world = World(session_seed(3, 0), n_bystanders=3)
    assert len(world.bystanders) == 3
    shown = 0
    for _ in range(int(60 / DT)):
        snap = world.snapshot()
        cam = snap.camera
        d = [math.hypot(st.x - cam.x, st.y - cam.y) for _, st in snap.people]
        assert snap.people[0][0] is world.look
        assert all(d[0] < di for di in d[1:])
        shown += len(snap.people) - 1
        world.step(world.acq_control(DT), DT)
    assert shown > 0.8 * 3 * int(60 / DT)  # bystanders are mostly kept, not just dropped
