"""The runaway guard: A1 and A3 act on M1's range only within the distances it was trained on."""

from __future__ import annotations

import math
import shutil
import tomllib

import numpy as np
import pytest

from follower.core.controller import control
from follower.core.guard import clamp_range
from follower.core.view import LastSeenSide, toward_unseen_head
from follower.policy.manifest import PolicyError, RangeGuard, load_manifest, parse_manifest, to_toml
from follower.policy.registry import load_policy


def test_the_range_is_clamped_and_the_bearing_kept():
    pose = np.array([[4.0, 3.0, 0.1, 0.2], [0.3, 0.0, 0.0, 0.0], [1.2, -0.5, 0.0, 0.0], [0.0, 0.0, 0.1, 0.3]])
    out, clamped = clamp_range(pose, 0.8, 3.5)
    r = np.hypot(out[:, 0], out[:, 1])
    assert r == pytest.approx([3.5, 0.8, math.hypot(1.2, 0.5), 0.8])
    assert clamped.tolist() == [True, True, False, True]
    assert math.atan2(out[0, 1], out[0, 0]) == pytest.approx(math.atan2(3.0, 4.0))
    assert np.array_equal(out[:, 2:], pose[:, 2:]) and np.array_equal(out[2], pose[2])


def test_a_guard_needs_an_ordered_interval_and_an_m1():
    with pytest.raises(ValueError, match="min_m must be below max_m"):
        RangeGuard(min_m=3.0, max_m=1.0, source="x")
    data = tomllib.loads((__import__("pathlib").Path("policies/a2/policy.toml")).read_text())
    data["range_guard"] = {"min_m": 0.8, "max_m": 3.5, "source": "x"}
    with pytest.raises((PolicyError, ValueError), match="needs an m1 model"):
        parse_manifest(data)


@pytest.mark.parametrize("approach", ["a1", "a3"])
def test_a_user_beyond_the_trained_distances_is_closed_on_not_backed_away_from(approach, tmp_path):
    """M1 told to see a user nearer than it was trained on would make the drone back away; with the guard
    the policy acts on the nearest trained distance instead."""
    folder = tmp_path / approach
    shutil.copytree(f"policies/{approach}", folder)
    manifest = load_manifest(folder)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (8, 60, 108, 3), dtype=np.uint8)
    odom = np.zeros((8, 2), np.float32)
    plain = load_policy(folder)
    pose = plain.infer(images, odom).pose
    r = np.hypot(pose[:, 0], pose[:, 1])
    lo, hi = float(np.max(r)) + 0.5, float(np.max(r)) + 1.5  # every estimate is nearer than "trained"
    guarded_manifest = manifest.model_copy(update={"range_guard": RangeGuard(min_m=lo, max_m=hi, source="test")})
    (folder / "policy.toml").write_text(to_toml(guarded_manifest))
    guarded = load_policy(folder)
    out = guarded.infer(images, odom)
    assert np.allclose(out.pose, pose)  # the estimate itself is reported as M1 made it
    expected_pose, clamped = clamp_range(pose, lo, hi)
    assert clamped.all()
    if approach == "a1":
        v = guarded.manifest.view  # the shipped A1 turns towards a head out of view, as before
        side = LastSeenSide(v.seen_confidence, v.seen_bearing_deg).update(out.view, pose)
        want = toward_unseen_head(control(expected_pose, odom.astype(np.float64), **guarded.controller_params()),
                                  out.view, side, rate=min(v.turn_rate, guarded.controller_params()["w_max"]),
                                  ax_scale=v.ax_scale)
        assert np.allclose(out.control, want, atol=1e-9)
    else:
        want = guarded.models["m3"].run(pose=expected_pose, odom=odom)["control"]
        assert np.allclose(out.control, want, atol=1e-6)
    # The unguarded policy would back away (ax < 0 on a near estimate); the guarded one does less of it.
    assert np.mean(out.control[:, 0]) > np.mean(plain.infer(images, odom).control[:, 0])
