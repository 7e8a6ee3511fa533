"""The training-size sweep (subsets, resume after a kill, with and without Ray, its figures) and the
closed-loop start-angle experiment, on toy data and 1-epoch runs of tiny sizes."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from follower.cli import main  # noqa: E402
from follower.experiments import sweep as S  # noqa: E402
from follower.dataset import Dataset, split  # noqa: E402
from follower.learn.toydata import write_toy_dataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep-data")
    # 5 sessions x 24 frames, one the test session, one held out for validation: 72 training frames
    data = write_toy_dataset(root / "toy.h5", sessions=5, frames=24, test=1, seed=0)
    test = write_toy_dataset(root / "users.h5", sessions=2, frames=24, test=0, seed=7)  # other "users"
    return data, test


def config(files, out, **kw) -> S.SweepConfig:
    data, test = files
    base = dict(data=str(data), test_data=str(test), out=str(out), sizes=(16, 32), replicas=(2, 1), seed=0,
                epochs_max=1, val_mode="sessions", val_sessions=1, test_frames=None)
    base.update(kw)
    return S.SweepConfig(**base)


def r2_by_run(out) -> dict:
    return {(r["size"], r["replica"]): r["r2"] for r in S.load_results(out)}


@pytest.fixture(scope="module")
def reference(files, tmp_path_factory):
    """An uninterrupted sweep without Ray: 16 frames x 2 replicas, 32 frames x 1."""
    out = tmp_path_factory.mktemp("reference")
    cfg = config(files, out)
    results = S.sweep(cfg, use_ray=False, progress=False, echo=lambda *_: None)
    return cfg, results


def test_the_subset_is_the_same_for_the_three_models_differs_across_replicas_and_follows_the_seed(files, tmp_path):
    cfg = config(files, tmp_path)
    digests = {}
    for size, r in [(16, 0), (16, 1), (16, 2), (32, 0)]:
        subsets = [S.training_subset(S.train_config(cfg, size, r, m)) for m in S.MODELS]
        d = {S.subset_digest(x) for x in subsets}
        assert len(d) == 1, f"T={size} r{r}: M1, M2, M3 would train on different frames"
        assert sum(len(rows) for _, rows in subsets[0]) == size
        digests[(size, r)] = d.pop()
    assert len(set(digests.values())) == len(digests), "two replicas share a subset"
    # The subset lies inside the training split: no validation or test frames.
    with Dataset(cfg.data) as ds:
        sp = split(ds, val_mode="sessions", val_sessions=1)
    allowed = {(s, int(i)) for s, rows in sp.train for i in rows}
    chosen = S.training_subset(S.train_config(cfg, 16, 0, "m1"))
    assert {(s, int(i)) for s, rows in chosen for i in rows} <= allowed
    # Fixed by the sweep's seed: the same again, another with another seed.
    again = config(files, tmp_path / "again")
    assert S.subset_digest(S.training_subset(S.train_config(again, 16, 1, "m2"))) == digests[(16, 1)]
    other = config(files, tmp_path, seed=1)
    assert S.subset_digest(S.training_subset(S.train_config(other, 16, 1, "m2"))) != digests[(16, 1)]


def test_a_tiny_sweep_without_ray_trains_evaluates_and_records_every_replica(reference, files):
    cfg, results = reference
    assert [(r["size"], r["replica"]) for r in results] == [(16, 0), (16, 1), (32, 0)]
    _, test = files
    for res in results:
        folder = S.replica_dir(cfg, res["size"], res["replica"])
        assert set(res["r2"]) == {"A1", "A2", "A3", "mean"}
        assert res["frames"] == 48  # every frame of both test sessions
        for a in ("A1", "A2", "A3"):
            assert all(math.isfinite(v) for v in res["r2"][a].values())
        # The three models trained on the replica's subset, with the replica's seed; the resume state is gone.
        for m in S.MODELS:
            run = json.loads((folder / m / "run.json").read_text())
            assert run["provenance"]["train_size"] == res["size"] and run["config"]["seed"] == res["seed"]
            assert not (folder / m / "checkpoint.pt").exists()
            # M1 trains with the shipped recipe's polar pose head; M2 and M3 have no pose head.
            assert run["provenance"]["pose_head"] == ("polar" if m == "m1" else "cartesian")
        assert res["subset"] == S.subset_digest(S.training_subset(S.train_config(cfg, res["size"], res["replica"], "m3")))
        # Replica 0 keeps its exported policies for the figures; the others do not.
        assert (folder / "a3" / "m3.onnx").exists() == (res["replica"] == 0)
    assert results[0]["seed"] != results[1]["seed"]


def test_a_killed_sweep_continues_where_it_stopped_and_ends_as_an_uninterrupted_one(reference, files, tmp_path):
    cfg, _ = reference
    out = tmp_path / "killed"
    argv = [sys.executable, "-m", "follower.cli", "experiments", "sweep", "--data", cfg.data, "--test-data",
            cfg.test_data, "--out", str(out), "--sizes", "16", "32", "--replicas", "2", "1", "--epochs-max", "1",
            "--val-sessions", "1", "--test-frames", "1000000", "--no-ray"]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while not list(out.glob("T*/r*/result.json")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = {p: (p.stat().st_mtime_ns, p.read_text()) for p in out.glob("T*/r*/result.json")}
    assert 1 <= len(finished) < 3, proc.stderr.read().decode()[-2000:]
    # The killed sweep already recorded the command that resumes it, for `experiments report`.
    assert (out / "command.txt").read_text().startswith("follower experiments sweep --data ")
    # Again, with the same command: the finished replicas are skipped (not rewritten), the rest done.
    assert main(argv[3:]) == 0
    for p, (mtime, text) in finished.items():
        assert p.stat().st_mtime_ns == mtime and p.read_text() == text
    assert r2_by_run(out) == r2_by_run(cfg.out)


def finishing_order(out) -> list[tuple[int, int]]:
    done = sorted(Path(out).glob("T*/r*/result.json"), key=lambda p: p.stat().st_mtime_ns)
    return [(json.loads(p.read_text())["size"], json.loads(p.read_text())["replica"]) for p in done]


def test_order_decides_which_sizes_finish_first_and_nothing_else(reference, files, tmp_path):
    cfg, _ = reference
    assert finishing_order(cfg.out)[0] == (32, 0)  # the default: largest first
    small = config(files, tmp_path / "small")
    S.sweep(small, use_ray=False, progress=False, echo=lambda *_: None, order="smallest")
    assert finishing_order(small.out) == [(16, 0), (16, 1), (32, 0)]
    assert r2_by_run(small.out) == r2_by_run(cfg.out)
    with pytest.raises(S.SweepError, match="order"):
        S.sweep(small, use_ray=False, progress=False, echo=lambda *_: None, order="random")


def test_another_configuration_in_the_same_folder_is_refused(reference, capsys):
    cfg, _ = reference
    with pytest.raises(S.SweepError, match="another sweep"):
        S.sweep(replace(cfg, epochs_max=2), use_ray=False, progress=False, echo=lambda *_: None)
    argv = ["experiments", "sweep", "--data", cfg.data, "--test-data", cfg.test_data, "--out", cfg.out,
            "--sizes", "16", "--epochs-max", "3", "--no-ray"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "another sweep" in err and "\n" not in err
    # A size larger than the training split is refused before anything trains.
    assert main([*argv[:6], "--out", str(Path(cfg.out).parent / "too-big"), "--sizes", "16", "49", "--no-ray"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: size 49 exceeds the 48 training frames of {cfg.data}"
    assert not (Path(cfg.out).parent / "too-big").exists()


def test_a_tiny_sweep_on_local_ray_gives_the_same_results(reference, tmp_path):
    ray = pytest.importorskip("ray")
    cfg, _ = reference
    out = tmp_path / "ray"
    try:
        results = S.sweep(replace(cfg, out=str(out)), use_ray=True, workers=2, progress=False, echo=lambda *_: None)
    finally:
        ray.shutdown()
    assert len(results) == 3
    assert r2_by_run(out) == r2_by_run(cfg.out)  # one thread per task: the same numbers as in turn


def test_sweep_plot_draws_every_figure_from_the_results(reference, tmp_path):
    cfg, _ = reference
    assert main(["experiments", "sweep-plot", cfg.out, "--out", str(tmp_path)]) == 0
    for name in ("r2_vs_size.png", "timeseries.png", "scatter.png", "frames.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert "| 32 | A3 | 1 |" in (tmp_path / "sweep.md").read_text()


def test_the_aggressive_segment_is_where_the_file_marks_aggressive_activity(tmp_path):
    from follower.experiments.figures import aggressive_segment
    from follower.dataset import write_dataset
    from follower.learn.toydata import toy_session
    from follower.sim.person import AGGRESSIVE

    names = ["stand", "walk", *sorted(AGGRESSIVE)]
    sessions = []
    for i, start in enumerate((None, 700)):  # session 1 turns aggressive at frame 700 for 16 s
        s = toy_session(f"s{i}", 1500, i)
        activity = np.zeros(1500, np.uint8)
        if start is not None:
            activity[start : start + 480] = names.index("dash")
        s.attrs.update(frame_activity=activity, activity_names=json.dumps(names))
        sessions.append(s)
    path = write_dataset(tmp_path / "a.h5", sessions, {"generator": "toydata"})
    with Dataset(path) as ds:
        session, rows, aggressive = aggressive_segment(ds)
    assert session == "s1" and rows.stop - rows.start == 480 and abs(rows.start - 700) <= 120
    assert aggressive.mean() > 0.7


# -- closed loop: approaching a still user ----------------------------------------------------------


def test_the_start_poses_lie_on_a_circle_around_the_user_facing_them():
    from follower.experiments.closed_loop import DISTANCE, approach_start
    from follower.sim.vehicles.world import StillUser

    user = StillUser()
    x, y, _, yaw = approach_start(user, 0.0)
    assert (x, y) == pytest.approx((user.x - DISTANCE, user.y)) and math.cos(yaw) == pytest.approx(1.0)
    x, y, _, yaw = approach_start(user, 90.0)
    assert math.hypot(x - user.x, y - user.y) == pytest.approx(DISTANCE)
    assert (math.cos(yaw), math.sin(yaw)) == pytest.approx(((user.x - x) / DISTANCE, (user.y - y) / DISTANCE), abs=1e-9)


def test_controller_c_on_the_true_pose_approaches_a_still_user_from_90_degrees(tmp_path):
    pytest.importorskip("mujoco")
    from follower.experiments.closed_loop import run_approach

    results = run_approach([], [90.0, 0.0], 2, 6.0, tmp_path, progress=False)
    flights = results["approaches"]["C(true pose)"]
    assert [len(flights["90"]), len(flights["0"])] == [2, 1]
    for m in flights["90"]:
        # Started 2.1 m (chord of 90 degrees at 1.5 m) from the target: C gets there within the flight.
        assert m["time_to_target"] is not None and 0.5 < m["time_to_target"] < 5.5
        assert m["final_position_error"] < 0.2 and m["final_yaw_error_deg"] < 10
        assert m["path_length"] > 1.5
    assert flights["0"][0]["time_to_target"] == pytest.approx(0.0, abs=0.1)  # starts at the target
    assert flights["0"][0]["path_length"] < flights["90"][0]["path_length"]
    for name in ("approach.png", "approach-90.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    assert "| C(true pose) | 90 | 2 |" in (tmp_path / "approach.md").read_text()
