"""Models back from policy folders: warm starts from a shipped policy, A3 on a shipped M1, and M3 trained
on an M1's estimates (pose_from) that only goes with that M1."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from follower.cli import main  # noqa: E402
from follower.learn import export as E  # noqa: E402
from follower.learn import train as T  # noqa: E402
from follower.dataset import Dataset  # noqa: E402
from follower.learn.from_onnx import load_from_policy, onnx_pose_predictions, unfold_batchnorms  # noqa: E402
from follower.learn.toydata import write_toy_dataset  # noqa: E402
from follower.policy.manifest import load_manifest  # noqa: E402

QUIET = {"progress": False, "echo": None}


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    """A toy dataset, two M1 runs (seeds 0 and 1) exported as A1 policies, and a second file of other users."""
    root = tmp_path_factory.mktemp("from_onnx")
    data = write_toy_dataset(root / "toy.h5", sessions=4, frames=20, test=1)
    other = write_toy_dataset(root / "other.h5", sessions=4, frames=20, test=1, seed=5)
    for seed in (0, 1):
        T.train(T.TrainConfig(model="m1", data=str(data), out=str(root / f"m1-{seed}"), seed=seed, epochs_max=2,
                              batch_size=16, pose_head="polar"), **QUIET)
        E.export_policy("A1", {"m1": root / f"m1-{seed}"}, root / f"a1-{seed}", metrics=False, echo=lambda line: None)
    with Dataset(data) as ds:
        image = ds.read(ds.sessions[0], "image")
    return root, data, other, image


def test_a_policy_folder_gives_back_the_model_it_flies(shipped):
    root, _, _, image = shipped
    model, record = T.load_trained(root / "a1-0")
    assert record["kind"] == "m1" and record["config"]["pose_head"] == "polar" and model.pose_head == "polar"
    manifest = load_manifest(root / "a1-0")
    assert record["sha256"] == manifest.models["m1"].sha256 and record["provenance"]["seed"] == 0
    with torch.no_grad():
        ours = model(torch.from_numpy(image)).numpy()
    np.testing.assert_allclose(ours, onnx_pose_predictions(root / "a1-0" / "m1.onnx", image), atol=1e-5)
    # the run it was exported from computes the same
    run_model, _ = T.load_trained(root / "m1-0")
    with torch.no_grad():
        np.testing.assert_allclose(ours, run_model(torch.from_numpy(image)).numpy(), atol=1e-5)
    assert model.folded_batchnorms  # the export folded the BatchNorms that follow a convolution


def test_unfolded_batchnorms_stay_identities_in_training_mode(shipped):
    root, _, _, image = shipped
    model, _ = load_from_policy(root / "a1-0")
    folded = list(model.folded_batchnorms)
    batch = torch.from_numpy(image)
    with torch.no_grad():
        before = model(batch)
    unfold_batchnorms(model, batch)
    assert model.folded_batchnorms == []
    with torch.no_grad():  # eval mode: the same function
        torch.testing.assert_close(model(batch), before, atol=1e-4, rtol=0)
    seen = {}
    modules = dict(model.named_modules())
    def keep(name):
        def hook(module, args, out):
            seen[name] = (args[0], out)
        return hook

    hooks = [modules[n].register_forward_hook(keep(n)) for n in folded]
    model.train()
    with torch.no_grad():
        model(batch)
    for h in hooks:
        h.remove()
    for name, (x, y) in seen.items():  # batch statistics undone by the scale and shift
        torch.testing.assert_close(y, x, atol=1e-3, rtol=1e-3, msg=name)


def test_a_run_can_start_from_a_policy_folder(shipped, tmp_path):
    root, data, _, _ = shipped

    def first_val_loss(init):
        out = tmp_path / init.name
        T.train(T.TrainConfig(model="m1", data=str(data), out=str(out), epochs_max=1, batch_size=16, pose_head="polar",
                              init=str(init), lr=1e-9), **QUIET)
        return T.load_trained(out)[1]["provenance"]["best_val_loss"]

    from_run, from_policy = first_val_loss(root / "m1-0"), first_val_loss(root / "a1-0")
    # the policy's file is recorded: the folder may hold another model by the time anyone asks
    provenance = T.load_trained(tmp_path / "a1-0")[1]["provenance"]
    assert provenance["init_sha256"] == load_manifest(root / "a1-0").models["m1"].sha256
    assert T.load_trained(tmp_path / "m1-0")[1]["provenance"]["init_sha256"] is None
    manifest = E.export_policy("A1", {"m1": tmp_path / "a1-0"}, tmp_path / "warm", metrics=False, echo=lambda line: None)
    assert manifest.provenance.training["m1"].lr == 1e-9
    card = (tmp_path / "warm" / "README.md").read_text()
    assert "Initial learning rate m1 1e-09 instead of 1e-3" in card and f"from `{root / 'a1-0'}` (sha256" in card
    fresh = T.train(T.TrainConfig(model="m1", data=str(data), out=str(tmp_path / "fresh"), epochs_max=1, batch_size=16,
                                  pose_head="polar", seed=7, lr=1e-9), **QUIET).best_val
    # The same start up to the BatchNorm statistics (a toy run's are far from converged; measured here
    # 2.00 from the run, 2.09 from the policy, 2.63 from fresh weights).
    assert abs(from_policy - from_run) < 0.25 * abs(fresh - from_run)
    with pytest.raises(T.TrainError, match="holds no m2"):
        T.train(T.TrainConfig(model="m2", data=str(data), out=str(tmp_path / "x"), epochs_max=1, init=str(root / "a1-0")),
                **QUIET)


def test_m3_learns_from_the_m1_estimates_and_goes_with_that_m1_only(shipped, tmp_path, capsys):
    root, _, other, _ = shipped
    a1 = tmp_path / "a1"
    shutil.copytree(root / "a1-0", a1)
    sha = load_manifest(a1).models["m1"].sha256
    # the pose input is the policy's M1 on the images, as ONNX Runtime computes it
    with Dataset(other) as ds:
        image = ds.read(ds.sessions[0], "image")
        pose = ds.read(ds.sessions[0], "pose")
    arrays = [{"image": torch.from_numpy(image), "pose": torch.from_numpy(pose)}]
    source = T.estimated_poses(a1, arrays, lambda line: None)
    assert source["sha256"] == sha and "image" not in arrays[0]
    np.testing.assert_allclose(arrays[0]["pose"].numpy(), onnx_pose_predictions(a1 / "m1.onnx", image), atol=1e-6)
    assert not np.allclose(arrays[0]["pose"].numpy(), pose, atol=1e-2)

    m3 = tmp_path / "m3"
    assert main(["train", "--model", "m3", "--data", str(other), "--out", str(m3), "--pose-from", str(a1),
                 "--epochs-max", "1", "--no-progress"]) == 0
    record = T.load_trained(m3)[1]
    assert record["provenance"]["pose_from"] == str(a1) and record["provenance"]["pose_from_sha256"] == sha
    assert "pose input: M1 of" in (m3 / "train.log").read_text()

    # exported with that M1: the very file, byte for byte, and the card says so
    manifest = E.export_policy("A3", {"m1": a1, "m3": m3}, tmp_path / "a3", data=other, metrics=False,
                               echo=lambda line: None)
    assert (tmp_path / "a3" / "m1.onnx").read_bytes() == (a1 / "m1.onnx").read_bytes()
    assert manifest.provenance.training["m3"].pose_from_sha256 == sha
    assert "not from the true poses" in (tmp_path / "a3" / "README.md").read_text()
    # with another M1 (a policy or a run) it is refused, naming the one to use
    for m1 in (root / "a1-1", root / "m1-0"):
        with pytest.raises(E.ExportError, match=f"export it with --m1 {a1}"):
            E.export_policy("A3", {"m1": m1, "m3": m3}, tmp_path / "bad", data=other, metrics=False,
                            echo=lambda line: None)

    # resuming against a different M1 in the same folder is refused; pose_from is for M3 only
    shutil.rmtree(a1)
    shutil.copytree(root / "a1-1", a1)
    assert main(["train", "--model", "m3", "--data", str(other), "--out", str(m3), "--pose-from", str(a1),
                 "--epochs-max", "2", "--no-progress"]) == 2
    assert "M1 changed" in capsys.readouterr().err
    assert main(["train", "--model", "m1", "--data", str(other), "--out", str(tmp_path / "y"), "--pose-from", str(a1)]) == 2
    assert "pose_from applies to m3 only" in capsys.readouterr().err
