"""Transmission artifacts: some frames damaged in bursts, each kind visibly changes the frame."""

from __future__ import annotations

import numpy as np

from follower.sim.artifacts import FROZEN, JPEG, MACROBLOCKS, NONE, Artifacts, frozen_band, jpeg, macroblocks


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (60, 108, 3), dtype=np.uint8)
    # Moving content, so that a frozen band differs from the new frame.
    return [np.roll(base, 3 * k, axis=1) for k in range(n)]


def test_each_kind_changes_the_frame_and_keeps_its_shape():
    rng = np.random.default_rng(1)
    a, b = _frames(2)
    for out in (jpeg(a, 5), macroblocks(a, rng), frozen_band(b, a, rng)):
        assert out.shape == a.shape and out.dtype == np.uint8
        assert np.mean(out != (b if out is not None and out is not a else a)) > 0.0
    assert np.abs(jpeg(a, 5).astype(int) - a).mean() > 5
    fb = frozen_band(b, a, np.random.default_rng(3))
    rows_from_a = np.all(fb == a, axis=(1, 2))
    assert rows_from_a.sum() >= 6 and np.all(fb[~rows_from_a] == b[~rows_from_a])


def test_a_few_percent_of_frames_hit_in_bursts():
    art = Artifacts(np.random.default_rng(5))
    kinds = np.array([art.apply(f)[1] for f in _frames(3000)])
    hit = kinds != NONE
    assert 0.01 < hit.mean() < 0.15
    assert {JPEG, MACROBLOCKS, FROZEN} <= set(kinds.tolist())
    starts = np.count_nonzero(hit[1:] & ~hit[:-1])
    assert hit.sum() > 1.5 * starts  # bursts, not isolated frames


def test_clean_frames_pass_unchanged_and_same_seed_same_damage():
    frames = _frames(600)
    outs = []
    for _ in range(2):
        art = Artifacts(np.random.default_rng(9))
        outs.append([art.apply(f) for f in frames])
    for (o1, k1), (o2, k2), f in zip(outs[0], outs[1], frames):
        assert k1 == k2 and np.array_equal(o1, o2)
        if k1 == NONE:
            assert np.array_equal(o1, f)
