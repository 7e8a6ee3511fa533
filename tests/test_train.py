"""Training: the flip augmentation, the loss going down, resuming, the time budget, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from follower.cli import main  # noqa: E402
from follower.learn import train as T  # noqa: E402
from follower.dataset import Dataset, split  # noqa: E402
from follower.learn.toydata import write_toy_dataset  # noqa: E402
from follower.files import sha256_file  # noqa: E402


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    # 4 sessions x 20 frames, one of them the test session: 48 training + 12 validation frames
    return write_toy_dataset(tmp_path_factory.mktemp("data") / "toy.h5", sessions=4, frames=20, test=1)


def test_flip_negates_exactly_y_theta_vy_ay_wz_and_mirrors_the_image():
    g = torch.Generator().manual_seed(0)
    batch = {
        "image": torch.randint(0, 256, (6, 60, 108, 3), dtype=torch.uint8, generator=g),
        "pose": torch.randn(6, 4, generator=g),
        "odom": torch.randn(6, 2, generator=g),
        "control": torch.randn(6, 4, generator=g),
    }
    mask = torch.tensor([True, False, True, True, False, False])
    out = T.flip(batch, mask)
    sign = {"pose": [1, -1, 1, -1], "odom": [1, -1], "control": [1, -1, 1, -1]}  # (x y z theta) (vx vy) (ax ay vz wz)
    for key, s in sign.items():
        s = torch.tensor(s, dtype=torch.float32)
        torch.testing.assert_close(out[key][mask], batch[key][mask] * s, rtol=0, atol=0)
        torch.testing.assert_close(out[key][~mask], batch[key][~mask], rtol=0, atol=0)
    # images mirrored left-right (the width axis), and only the flipped ones
    assert torch.equal(out["image"][mask], batch["image"][mask].flip(2))
    assert torch.equal(out["image"][~mask], batch["image"][~mask])
    assert not torch.equal(out["image"][mask], batch["image"][mask])
    # the input is not modified, and flipping twice is the identity
    again = T.flip(out, mask)
    for key in batch:
        assert torch.equal(again[key], batch[key])
    assert T.FLIP_COLUMNS == {"pose": (1, 3), "odom": (1,), "control": (1, 3)}


def test_photometric_changes_colours_not_geometry_and_repeats_with_the_seed():
    g = torch.Generator().manual_seed(1)
    # A bright square on a mid-grey background: augmentation may recolour it but never move it.
    image = torch.full((200, 60, 108, 3), 90, dtype=torch.uint8)
    image[:, 20:40, 50:70] = torch.randint(150, 256, (200, 1, 1, 3), dtype=torch.uint8, generator=g)
    out = T.photometric(image, np.random.default_rng(5), p=0.8)
    again = T.photometric(image, np.random.default_rng(5), p=0.8)
    assert out.dtype == torch.uint8 and out.shape == image.shape and torch.equal(out, again)
    changed = (out.int() - image.int()).abs().amax(dim=(1, 2, 3)) > 2
    assert 0.7 < changed.float().mean() < 0.9  # p = 0.8 of the images; the rest untouched
    assert torch.equal(out[~changed], image[~changed])
    for img in out[changed]:
        inside, outside = img[22:38, 52:68].float().mean(), img[:, :45].float().mean()
        assert inside > outside  # the square stays where it was, brighter than its background
    brightness = out[changed].float().mean(dim=(1, 2, 3))
    assert brightness.max() - brightness.min() > 40  # exposure varies a lot
    assert not torch.equal(out, T.photometric(image, np.random.default_rng(6), p=0.8))


def test_the_standard_test_set_is_never_trained_on(tmp_path):
    from follower.dataset import TEST_SEED, write_dataset
    from follower.learn.toydata import toy_session

    def made_with(seed):
        attrs = {"generator": "follower.sim.acquire", "seed": seed, "test_sessions": "[]"}
        return write_dataset(tmp_path / f"seed{seed}.h5", (toy_session(f"session_{i:02d}", 8, i) for i in range(3)), attrs)

    def run(path):
        cfg = T.TrainConfig(model="m3", data=str(path), out=str(tmp_path / path.stem), val_mode="sessions",
                            val_sessions=1, epochs_max=1)
        return T.train(cfg, progress=False, echo=lambda m: None)

    with pytest.raises(T.TrainError, match="standard unseen-user test set"):
        run(made_with(TEST_SEED))
    assert run(made_with(TEST_SEED + 1)).epochs == 1  # any other seed trains


def test_what_each_model_learns_from():
    assert T.INPUTS == {"m1": ("image",), "m2": ("image", "odom"), "m3": ("pose", "odom")}  # M3: true poses
    assert T.TARGET == {"m1": "pose", "m2": "control", "m3": "control"}


def test_summed_mae():
    pred = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    target = torch.tensor([[0.0, 2.0], [1.0, 0.0]])
    assert float(T.summed_mae(pred, target)) == pytest.approx((1 + 2) / 2 + (0 + 4) / 2)


def test_subsample_is_seeded_and_sized(data):
    with Dataset(data) as ds:
        sp = split(ds)
    a = T.subsample(sp.train, 10, seed=3)
    b = T.subsample(sp.train, 10, seed=3)
    c = T.subsample(sp.train, 10, seed=4)
    assert sum(len(r) for _, r in a) == 10
    assert [(s, r.tolist()) for s, r in a] == [(s, r.tolist()) for s, r in b]
    assert [(s, r.tolist()) for s, r in a] != [(s, r.tolist()) for s, r in c]
    with pytest.raises(T.TrainError):
        T.subsample(sp.train, 10_000, seed=0)


def test_a_few_epochs_of_m1_lower_the_loss_and_restore_the_best(data, tmp_path):
    cfg = T.TrainConfig(model="m1", data=str(data), out=str(tmp_path / "m1"), epochs_max=3, batch_size=16)
    r = T.train(cfg, progress=False, echo=None)
    losses = [h["train_loss"] for h in r.history]
    assert len(losses) == 3 and losses[-1] < losses[0]
    assert r.stop_reason == "epochs_max"
    vals = [h["val_loss"] for h in r.history]
    assert r.best_val == min(vals) and r.best_epoch == 1 + int(np.argmin(vals))
    for name in ("checkpoint.pt", "model.pt", "run.json", "history.json", "train.log"):
        assert (tmp_path / "m1" / name).exists(), name
    run = json.loads((tmp_path / "m1" / "run.json").read_text())
    assert run["provenance"]["train_size"] == 48 and run["provenance"]["precision"] == "bf16"
    assert len(run["provenance"]["dataset_sha256"]) == 64


def test_best_epoch_is_restored_not_the_last(data, tmp_path):
    # M3 in fp32 is exact: the saved model reproduces the best validation loss
    cfg = T.TrainConfig(model="m3", data=str(data), out=str(tmp_path / "m3"), epochs_max=8, batch_size=8, lr=3e-2)
    r = T.train(cfg, progress=False, echo=None)
    model, record = T.load_trained(tmp_path / "m3")
    with Dataset(data) as ds:
        val = T.load_arrays(ds, split(ds).val, ("pose", "odom", "control"))
    assert T.evaluate(model, "m3", val, "fp32") == pytest.approx(r.best_val, rel=1e-6)
    assert record["provenance"]["best_epoch"] == r.best_epoch


def test_resume_continues_exactly_where_it_stopped(data, tmp_path):
    base = dict(model="m3", data=str(data), batch_size=8)
    straight = T.train(T.TrainConfig(out=str(tmp_path / "a"), epochs_max=4, **base), progress=False, echo=None)
    first = T.train(T.TrainConfig(out=str(tmp_path / "b"), epochs_max=2, **base), progress=False, echo=None)
    assert first.epochs == 2
    resumed = T.train(T.TrainConfig(out=str(tmp_path / "b"), epochs_max=4, **base), progress=False, echo=None)
    assert resumed.epochs == 4
    assert [h["val_loss"] for h in resumed.history] == pytest.approx([h["val_loss"] for h in straight.history], rel=1e-6)
    assert "resume m3 after epoch 2" in (tmp_path / "b" / "train.log").read_text()
    # a different run in the same folder is refused
    with pytest.raises(T.TrainError, match="different run"):
        T.train(T.TrainConfig(out=str(tmp_path / "b"), epochs_max=4, **{**base, "seed": 5}), progress=False, echo=None)


def test_time_budget_stops_between_epochs(data, tmp_path):
    cfg = T.TrainConfig(model="m3", data=str(data), out=str(tmp_path / "t"), epochs_max=50, time_budget_min=0.0)
    r = T.train(cfg, progress=False, echo=None)
    assert r.stop_reason == "time_budget" and r.epochs == 1


def test_train_command_runs_and_resumes(data, tmp_path, capsys):
    out = tmp_path / "cli"
    argv = ["train", "--model", "m2", "--data", str(data), "--out", str(out), "--no-progress", "--size", "20",
            "--seed", "1", "--epochs-max"]
    assert main(argv + ["1"]) == 0
    assert main(argv + ["2"]) == 0  # the same command with more epochs resumes
    history = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2]
    assert json.loads((out / "run.json").read_text())["provenance"]["train_size"] == 20
    assert "images/s" in (out / "train.log").read_text()
    assert main(["train", "--model", "m2", "--data", str(tmp_path / "none.h5"), "--out", str(tmp_path / "x")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_resume_refuses_a_dataset_that_changed(tmp_path):
    data = write_toy_dataset(tmp_path / "d.h5", sessions=3, frames=16, test=1, seed=0)
    cfg = T.TrainConfig(model="m3", data=str(data), out=str(tmp_path / "r"), epochs_max=1)
    T.train(cfg, progress=False, echo=None)
    write_toy_dataset(tmp_path / "d.h5", sessions=3, frames=16, test=1, seed=1)  # regenerated in place
    cfg.epochs_max = 2
    with pytest.raises(T.TrainError, match="changed since the run"):
        T.train(cfg, progress=False, echo=None)


def test_the_polar_pose_head_returns_cartesian_poses_with_theta_wrapped():
    from follower.learn import models

    m = models.build("m1", "polar").eval()
    assert models.count_parameters(m) == models.PARAMETER_COUNTS["m1"]  # the same network, read differently
    raw = torch.tensor([[2.0, 0.5, 0.3, 4.0], [1.0, -3.0, -0.2, -3.5]])
    m.head[-1].weight.data.zero_()
    m.head[-1].bias.data.copy_(raw[0])
    image = torch.zeros(1, 60, 108, 3, dtype=torch.uint8)
    pose = m(image)[0]
    torch.testing.assert_close(pose, torch.tensor([2 * np.cos(0.5), 2 * np.sin(0.5), 0.3, 4.0 - 2 * np.pi], dtype=torch.float32))
    torch.testing.assert_close(models.wrap(raw[:, 3]), torch.tensor([4.0 - 2 * np.pi, -3.5 + 2 * np.pi], dtype=torch.float32))
    back = models.to_polar(pose[None])[0]
    torch.testing.assert_close(back, torch.tensor([2.0, 0.5, 0.3, 4.0 - 2 * np.pi], dtype=torch.float32))
    with pytest.raises(ValueError, match="pose_head"):
        models.build("m2", "polar")
    with pytest.raises(T.TrainError, match="m1 only"):
        T.TrainConfig(model="m3", data="d.h5", out="o", pose_head="polar")


def test_the_polar_loss_counts_the_lateral_error_and_wraps_theta():
    pose = torch.tensor([[2.0, 0.0, 0.1, np.pi - 0.05]], dtype=torch.float32)
    # range right, bearing off by 0.1 rad at 2 m (0.2 m sideways), theta just across the +-pi seam
    raw = torch.tensor([[2.0, 0.1, 0.1, -np.pi + 0.05]], dtype=torch.float32)
    errors = T.polar_pose_errors(raw, pose)[0]
    torch.testing.assert_close(errors, torch.tensor([0.0, 0.2, 0.0, 0.1]), atol=1e-5, rtol=0)
    # the same head seen from behind, answered with +pi or -pi, costs the same
    a = T.polar_pose_errors(torch.tensor([[2.0, 0.0, 0.1, np.pi]], dtype=torch.float32), pose)
    b = T.polar_pose_errors(torch.tensor([[2.0, 0.0, 0.1, -np.pi]], dtype=torch.float32), pose)
    torch.testing.assert_close(a, b)


def test_a_polar_m1_trains_exports_and_warm_starts(data, tmp_path):
    from follower.learn.export import export_policy
    from follower.policy.onnx import session

    cfg = T.TrainConfig(model="m1", data=str(data), out=str(tmp_path / "p"), epochs_max=2, batch_size=16, pose_head="polar")
    r = T.train(cfg, progress=False, echo=None)
    model, record = T.load_trained(tmp_path / "p")
    assert model.pose_head == "polar" and record["provenance"]["pose_head"] == "polar"
    # the warm start begins from the best weights (a learning rate of 1e-9 leaves them where they were)
    T.train(T.TrainConfig(model="m1", data=str(data), out=str(tmp_path / "w"), epochs_max=1, batch_size=16,
                          pose_head="polar", init=str(tmp_path / "p"), lr=1e-9), progress=False, echo=None)
    warm, _ = T.load_trained(tmp_path / "w")
    for name in ("backbone.stem.weight", "head.4.weight"):
        torch.testing.assert_close(warm.state_dict()[name], model.state_dict()[name], atol=1e-6, rtol=0)
    assert not torch.allclose(T.models.build("m1", "polar").state_dict()["head.4.weight"], model.state_dict()["head.4.weight"])
    assert "weights from" in (tmp_path / "w" / "train.log").read_text()
    with pytest.raises(T.TrainError, match="holds m1, not m3"):
        T.train(T.TrainConfig(model="m3", data=str(data), out=str(tmp_path / "x"), epochs_max=1, init=str(tmp_path / "p")),
                progress=False, echo=None)
    manifest = export_policy("A1", {"m1": tmp_path / "p"}, tmp_path / "a1", metrics=False, echo=lambda line: None)
    assert manifest.provenance.training["m1"].pose_head == "polar"
    assert "polar pose head" in (tmp_path / "a1" / "README.md").read_text()
    with Dataset(data) as ds:
        image = ds.read(ds.sessions[0], "image")[:8]
    onnx_pose = session(tmp_path / "a1" / "m1.onnx").run(None, {"image": image})[0]
    with torch.no_grad():
        torch_pose = model(torch.from_numpy(image)).numpy()
    np.testing.assert_allclose(onnx_pose, torch_pose, atol=1e-4)
    assert np.all(np.abs(onnx_pose[:, 3]) <= np.pi + 1e-6)


def test_a_checkpoint_from_before_a_config_key_existed_resumes(data, tmp_path):
    base = dict(model="m3", data=str(data), out=str(tmp_path / "old"), batch_size=8)
    T.train(T.TrainConfig(epochs_max=1, **base), progress=False, echo=None)
    ckpt = tmp_path / "old" / "checkpoint.pt"
    state = torch.load(ckpt, weights_only=False)
    for key in ("pose_head", "init"):  # as written by the code before these options
        del state["identity"][key]
    torch.save(state, ckpt)
    assert T.train(T.TrainConfig(epochs_max=2, **base), progress=False, echo=None).epochs == 2


def test_several_files_train_as_one_on_the_first_ones_split(tmp_path):
    """The first file's split (its test session, the same held-out user as when it is trained on alone);
    the other file's non-test users added to training under "<stem>/<session>"; the run records each file."""
    from follower.dataset import CombinedDataset
    from follower.learn.export import export_policy

    a = write_toy_dataset(tmp_path / "primary.h5", sessions=4, frames=12, test=1, seed=0)
    b = write_toy_dataset(tmp_path / "extra.h5", sessions=3, frames=10, test=1, seed=1)
    with Dataset(a) as one:
        alone = split(one, val_mode="sessions", val_sessions=1)
    with CombinedDataset([a, b]) as both:
        sp = split(both, val_mode="sessions", val_sessions=1)
        assert [s for s, _ in sp.val] == [s for s, _ in alone.val]
        assert [s for s, _ in sp.test] == ["s03"]
        assert [s for s, _ in sp.train] == [s for s, _ in alone.train] + ["extra/s00", "extra/s01"]
        arrays = T.load_arrays(both, sp.train, ("image", "control"))
    with Dataset(a) as da, Dataset(b) as db:
        expected = [da.read(s, "image") for s, _ in alone.train] + [db.read(s, "image") for s in ("s00", "s01")]
        labels = [db.read(s, "control") for s in ("s00", "s01")]
    np.testing.assert_array_equal(arrays["image"].numpy(), np.concatenate(expected))
    np.testing.assert_array_equal(arrays["control"].numpy()[-20:], np.concatenate(labels))

    cfg = T.TrainConfig(model="m1", data=[str(a), str(b)], out=str(tmp_path / "r"), val_mode="sessions",
                        val_sessions=1, epochs_max=1, batch_size=16)
    assert T.train(cfg, progress=False, echo=None).epochs == 1
    provenance = json.loads((tmp_path / "r" / "run.json").read_text())["provenance"]
    assert provenance["train_size"] == 2 * 12 + 2 * 10 and provenance["dataset"] == f"{a} + {b}"
    assert provenance["dataset_files"] == {str(a): sha256_file(a), str(b): sha256_file(b)}
    cfg.epochs_max = 2
    assert T.train(cfg, progress=False, echo=None).epochs == 2  # resumes
    manifest = export_policy("A1", {"m1": tmp_path / "r"}, tmp_path / "a1", metrics=False, echo=lambda line: None)
    assert manifest.provenance.dataset == str(a)  # the parity check ran on the first file, not "extra"
    assert manifest.provenance.training["m1"].dataset_files == provenance["dataset_files"]
    # the order of the files is part of the run: it says whose split it is
    with pytest.raises(T.TrainError, match="holds a different run"):
        T.train(T.TrainConfig(model="m1", data=[str(b), str(a)], out=str(tmp_path / "r"), val_mode="sessions",
                              val_sessions=1, epochs_max=3, batch_size=16), progress=False, echo=None)
    # one file in a list is the same run as the file alone
    assert T.TrainConfig(model="m1", data=[str(a)], out="x").identity() == T.TrainConfig(model="m1", data=str(a), out="x").identity()


def test_several_files_refuse_the_same_people_twice_and_the_test_set(tmp_path):
    from follower.dataset import TEST_SEED, CombinedDataset, DatasetError, write_dataset
    from follower.learn.toydata import toy_session

    def made_with(seed, name):
        attrs = {"generator": "follower.sim.acquire", "seed": seed, "test_sessions": "[]"}
        return write_dataset(tmp_path / f"{name}.h5", (toy_session(f"session_{i:02d}", 8, i) for i in range(3)), attrs)

    a, again, other, test = made_with(5, "a"), made_with(5, "again"), made_with(6, "other"), made_with(TEST_SEED, "t")
    with pytest.raises(DatasetError, match="same seed"):
        CombinedDataset([a, other, again])
    with pytest.raises(DatasetError, match="standard unseen-user test set"):
        CombinedDataset([a, test])
    with pytest.raises(DatasetError, match="no such file"):
        CombinedDataset([a, tmp_path / "none.h5"])
    (tmp_path / "sub").mkdir()
    with pytest.raises(DatasetError, match="also named"):
        CombinedDataset([a, made_with(7, "sub/a")])
    with CombinedDataset([a, other]) as both:
        assert len(both.sessions) == 6
        with pytest.raises(DatasetError, match="no session"):
            both.read("nobody", "image")
