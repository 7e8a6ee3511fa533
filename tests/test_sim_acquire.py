"""Acquisition end to end with the real MuJoCo renderer: schema, labels, geometry, determinism, bad input."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("h5py")
# The renderer module picks the headless GL backend; it must be imported before mujoco is.
render = pytest.importorskip("follower.sim.render")

from follower.cli import main  # noqa: E402
from follower.core.controller import control  # noqa: E402
from follower.dataset import FIELDS, Dataset, split  # noqa: E402
from follower.sim.acquire import AcquireConfig, acquire, default_renderer, record_session, default_test_sessions  # noqa: E402
from follower.sim.person import sample_look  # noqa: E402
from follower.core.camera import project  # noqa: E402
from follower.sim.state import CameraState, Lighting, PersonState, Snapshot, head_centre  # noqa: E402

TINY = AcquireConfig(users=3, minutes=0.06, seed=11, test_sessions=1)  # 108 frames per session


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("acq") / "tiny.h5"
    acquire(path, TINY, workers=1, show_progress=False)
    return path


def test_schema_shapes_and_attributes(tiny):
    with Dataset(tiny) as ds:
        assert ds.sessions == ["session_00", "session_01", "session_02"]
        assert len(ds) == 3 * TINY.frames
        assert ds.test_sessions() == default_test_sessions(TINY) and len(ds.test_sessions()) == 1
        assert json.loads(ds.attrs["test_sessions"]) == ds.test_sessions()
        sp = split(ds, val_mode="frames", val_frames=30)
        assert sp.count(sp.test) == TINY.frames and sp.count(sp.val) == 30
        for s in ds:
            for name, (shape, dtype) in FIELDS.items():
                a = getattr(s, name)
                assert a.shape == (TINY.frames, *shape) and a.dtype == dtype
            assert np.allclose(np.diff(s.t), 1 / 30)
            assert 1.60 <= s.attrs["user_height"] <= 1.97
            assert s.attrs["headwear"] in ("none", "cap", "headband")
            for key in ("frame_lights", "frame_artifact", "frame_people", "frame_crowd", "frame_crouch", "frame_activity"):
                assert s.attrs[key].shape == (TINY.frames,)
            assert s.image.std() > 10  # a picture, not a blank


def test_labels_are_controller_c_on_pose_and_true_velocity(tiny):
    with Dataset(tiny) as ds:
        for s in ds:
            expected = control(s.pose.astype(np.float64), s.velocity.astype(np.float64))
            assert np.allclose(s.control, expected, atol=1e-6)
            # Odometry is a held, noisy version of the velocity: few distinct values, close to the truth.
            changes = np.count_nonzero(np.any(np.diff(s.odom, axis=0) != 0, axis=1))
            assert changes <= TINY.frames / 4
            assert np.abs(s.odom - s.velocity).mean() < 0.3


def test_head_projects_inside_the_image(tiny):
    with Dataset(tiny) as ds:
        pose = np.concatenate([ds.read(s, "pose") for s in ds.sessions]).astype(np.float64)
    uv = project(pose[:, :3])
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 108) & (uv[:, 1] >= 0) & (uv[:, 1] < 60)
    assert inside.mean() > 0.9
    d = np.hypot(pose[:, 0], pose[:, 1])
    assert 0.5 < np.median(d) < 2.2


def _head_pixels(renderer, look, distance: float) -> tuple[int, tuple[float, float], tuple[float, float]]:
    """Pixels the person's head changes, their centroid, and where `project` puts the head."""
    me = PersonState(x=0.0, y=0.0, body_yaw=0.0, head_yaw=0.0)
    head = head_centre(look, me)
    cam = CameraState(x=distance, y=0.0, z=float(head[2]), yaw=math.pi)  # facing the face
    lights = Lighting(spot_on=(False, False))
    with_person = renderer.render(Snapshot(cam, ((look, me),), lights)).astype(int)
    empty = renderer.render(Snapshot(cam, (), lights)).astype(int)
    diff = np.abs(with_person - empty).sum(axis=2) > 30
    u, v = project(np.array([distance, 0.0, 0.0]))
    rows = np.arange(diff.shape[0])[:, None]
    head_only = diff & (rows < v + 0.9 * 0.11 * 67.0 / distance)  # above the chin
    ys, xs = np.nonzero(head_only)
    return int(head_only.sum()), (float(xs.mean() + 0.5), float(ys.mean() + 0.5)), (u, v)


def test_projected_head_shrinks_with_distance_and_sits_where_projected():
    look = sample_look(np.random.default_rng(3), headwear="none")
    r = default_renderer()
    try:
        r.new_session([look], np.random.default_rng(0))
        near, c_near, p_near = _head_pixels(r, look, 1.0)
        far, c_far, p_far = _head_pixels(r, look, 2.0)
    finally:
        r.close()
    assert near > 2.5 * far > 0  # area goes with 1/d^2
    for (cu, cv), (pu, pv) in ((c_near, p_near), (c_far, p_far)):
        assert abs(cu - pu) < 2.0 and abs(cv - pv) < 3.0


def test_same_seed_same_bytes_for_one_or_two_workers(tiny, tmp_path):
    other = tmp_path / "two.h5"
    acquire(other, TINY, workers=2, show_progress=False)
    with Dataset(tiny) as a, Dataset(other) as b:
        assert a.sessions == b.sessions
        for s in a.sessions:
            for key in FIELDS:
                assert a.read(s, key).tobytes() == b.read(s, key).tobytes(), (s, key)
    # And a different seed gives different data.
    r = default_renderer()
    try:
        s1 = record_session(0, AcquireConfig(minutes=0.02, seed=12), r)
        s2 = record_session(0, AcquireConfig(minutes=0.02, seed=12), r)
        s3 = record_session(0, AcquireConfig(minutes=0.02, seed=13), r)
    finally:
        r.close()
    assert s1.image.tobytes() == s2.image.tobytes() and s1.pose.tobytes() == s2.pose.tobytes()
    assert s1.pose.tobytes() != s3.pose.tobytes()


def test_unwritable_output_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "missing" / "x.h5"
    assert main(["sim", "acquire", "--users", "1", "--minutes", "0.01", "--out", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "does not exist" in err
    assert main(["sim", "acquire", "--users", "1", "--minutes", "0.01", "--out", str(tmp_path)]) == 2
    assert str(tmp_path) in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_corrupt_or_truncated_input_to_preview_is_a_clear_error(tiny, tmp_path, capsys):
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not an hdf5 file" * 100)
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(tiny.read_bytes()[: tiny.stat().st_size // 3])
    for bad in (garbage, truncated, tmp_path / "absent.h5"):
        rc = main(["sim", "preview", str(bad), "--out", str(tmp_path / "p.png")])
        err = capsys.readouterr().err
        assert rc == 2 and str(bad) in err, err
    assert main(["sim", "preview", str(tiny), "--out", str(tmp_path / "p.png"), "--frames", "6"]) == 0
    import cv2

    sheet = cv2.imread(str(tmp_path / "p.png"))
    assert sheet is not None and sheet.shape[1] == 6 * 324 + 5 * 2


@pytest.mark.parametrize("sig, workers", [(signal.SIGINT, 1), (signal.SIGTERM, 2)])
def test_interrupted_acquire_leaves_no_file(tmp_path, sig, workers):
    out = tmp_path / "big.h5"
    cmd = [sys.executable, "-m", "follower.cli", "sim", "acquire", "--users", "4", "--minutes", "2",
           "--workers", str(workers), "--out", str(out)]
    # A process that inherits an ignored SIGINT keeps it ignored (pytest-xdist's workers ignore it), as
    # a shell's background job would; give the child the default a terminal's Ctrl-C meets.
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=Path(__file__).parents[1],
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 20
    partial = out.with_name(out.name + ".partial")
    while not partial.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)  # mid-way through rendering
    assert proc.poll() is None and partial.exists()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 130, err.decode()[-500:]
    assert sorted(os.listdir(tmp_path)) == []


def test_card_writes_figures_and_a_mean_predictor_scores_at_most_zero(tiny, tmp_path):
    from follower.sim.card import make_card, r2

    written = make_card(tiny, tmp_path)
    assert [p.name for p in written] == ["dataset_hist.png", "dataset_examples.png", "dataset_stats.json"]
    stats = json.loads((tmp_path / "img" / "dataset_stats.json").read_text())
    assert stats["frames"] == 3 * TINY.frames and stats["sessions"] == 3
    assert all(v <= 1e-9 for v in stats["mean_predictor_r2_test"].values())
    y = np.random.default_rng(0).normal(size=(50, 4))
    assert np.allclose(r2(y, np.broadcast_to(y.mean(axis=0), y.shape)), 0.0)
    assert np.allclose(r2(y, y), 1.0)


def test_a_worker_whose_renderer_cannot_start_fails_the_run_instead_of_hanging(tmp_path, monkeypatch):
    from follower.sim.acquire import WorkerError

    out = tmp_path / "never.h5"
    # Fresh worker processes inherit this and cannot load MuJoCo (this process has loaded it already).
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    t0 = time.monotonic()
    with pytest.raises(WorkerError, match="renderer failed to start.*MUJOCO_GL"):
        acquire(out, AcquireConfig(users=2, minutes=0.01), workers=2, show_progress=False)
    assert time.monotonic() - t0 < 30
    assert sorted(os.listdir(tmp_path)) == []


def test_conditions_reach_the_file_and_a_near_standoff_backs_off_nearer(tmp_path):
    import json

    from follower.sim.acquire import AcquireConfig, STANDOFF_LIMITS, acquire, acquisition_params
    from follower.sim.world import Conditions

    assert STANDOFF_LIMITS == (0.8, 3.5)
    assert acquisition_params(AcquireConfig()).min_distance == 0.9  # the default is untouched
    assert acquisition_params(AcquireConfig(standoff=(0.8, 3.5))).min_distance == pytest.approx(0.7)
    cond = Conditions(bystanders=(3, 3), crowd_behind=1.0, dark_gap_s=5.0, dark_level=(0.01, 0.02))
    path = acquire(tmp_path / "c.h5", AcquireConfig(users=1, minutes=0.2, seed=3, test_sessions=0, supersample=1,
                                                    conditions=cond), workers=1, show_progress=False)
    with Dataset(path) as ds:
        assert json.loads(ds.attrs["conditions"])["bystanders"] == [3, 3]
        attrs = ds.session_attrs("session_00")
        assert attrs["bystanders"] == 3 and np.max(attrs["frame_crowd"]) >= 2
