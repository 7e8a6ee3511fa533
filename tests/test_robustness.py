"""The robustness sets: made from their own seeds, refused by training, scored beside the standard set."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("h5py")
pytest.importorskip("follower.sim.render")

from follower.cli import main  # noqa: E402
from follower.dataset import ROBUSTNESS_SEEDS, Dataset, held_out  # noqa: E402
from follower.experiments import robustness as R  # noqa: E402
from follower.sim.acquire import AcquireConfig, acquire  # noqa: E402

POLICIES = ["policies/a1", "policies/a2", "policies/a3"]


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    folder = tmp_path_factory.mktemp("robust")
    R.make(folder, ["far", "crowd"], workers=1, users=1, minutes=0.1, progress=False)
    acquire(folder / R.STANDARD_FILE, AcquireConfig(users=1, minutes=0.1, seed=9001, test_sessions=0, supersample=1),
            workers=1, show_progress=False)
    acquire(folder / "train.h5", AcquireConfig(users=2, minutes=0.1, seed=5, test_sessions=0, supersample=1),
            workers=1, show_progress=False)
    return folder


def test_each_set_has_its_own_seed_and_conditions_and_training_refuses_it(sets, tmp_path, capsys):
    with Dataset(sets / "robust-far.h5") as ds:
        assert int(ds.attrs["seed"]) == ROBUSTNESS_SEEDS["far"]
        assert json.loads(ds.attrs["standoff"]) == [2.0, 3.5]
        assert held_out(ds.attrs) == "the far robustness set (seed 9101)"
        pose = ds.read("session_00", "pose")
        assert np.median(np.hypot(pose[:, 0], pose[:, 1])) > 1.9
    with Dataset(sets / "robust-crowd.h5") as ds:
        assert ds.session_attrs("session_00")["bystanders"] == 3
    rc = main(["train", "--model", "m3", "--data", str(sets / "robust-crowd.h5"), "--out", str(tmp_path / "m3"),
               "--no-progress"])
    assert rc != 0 and not (tmp_path / "m3" / "model.pt").exists()
    assert "is the crowd robustness set (seed 9102): never train on it" in capsys.readouterr().err


def test_scored_frames_are_the_sets_condition_and_the_odometry_fit_stands_beside(sets, tmp_path):
    res = R.evaluate_sets(sets, POLICIES, sets / "train.h5", ["standard", "far", "crowd"], progress=False)
    crowd = res["sets"]["crowd"]
    with Dataset(sets / "robust-crowd.h5") as ds:
        assert crowd["frames"] == int(np.sum(ds.session_attrs("session_00")["frame_crowd"] >= 2)) > 0
    assert res["sets"]["far"]["frames"] == 180
    for r in res["sets"].values():
        assert set(r["approaches"]) == {"A1", "A2", "A3"}
        assert set(r["odometry_linear"]) == {"ax", "ay", "vz", "wz"}
        assert "range" in r["approaches"]["A1"]["pose_r2"] and not r["approaches"]["A2"]["pose_r2"]
    R.write(res, tmp_path)
    md = (tmp_path / "robustness.md").read_text()
    assert "odometry alone" in md and "paper" in md and (tmp_path / "robustness.png").stat().st_size > 10_000
    assert all(" < " in b for b in R.below_paper(res))


def test_a_file_is_refused_for_a_set_it_is_not(sets, tmp_path):
    (tmp_path / "robust-far.h5").symlink_to(sets / "robust-crowd.h5")
    with pytest.raises(ValueError, match="not the far set"):
        R.evaluate_sets(tmp_path, POLICIES, sets / "train.h5", ["far"], progress=False)
    with pytest.raises(ValueError, match="fitted on training data"):
        R.odometry_fit(sets / "robust-far.h5")
