"""Controller C in torch (M1's control loss) against the numpy controller the daemon flies."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from follower.core.controller import control  # noqa: E402
from follower.learn import control_loss as CL  # noqa: E402
from follower.learn import train as T  # noqa: E402
from follower.learn.toydata import write_toy_dataset  # noqa: E402


def random_poses(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    # near and far heads, all around, drones at rest and fast: every clip binds somewhere
    pose = np.column_stack([rng.uniform(-1, 4, n), rng.uniform(-3, 3, n), rng.uniform(-1, 1, n), rng.uniform(-np.pi, np.pi, n)])
    odom = rng.uniform(-2, 2, (n, 2))
    odom[:10] = 0.0
    return pose.astype(np.float32), odom.astype(np.float32)


def test_the_torch_controller_is_controller_c():
    pose, odom = random_poses(5000)
    want = control(pose, odom)
    got = CL.control(torch.from_numpy(pose), torch.from_numpy(odom)).numpy()
    np.testing.assert_allclose(got, want, atol=2e-5)
    # the sample covers the saturated and the linear regimes of each horizontal command
    for col, limit in ((0, 1.0), (1, 1.0), (3, 2.0)):
        assert (np.abs(want[:, col]) >= limit - 1e-9).mean() > 0.05
        assert (np.abs(want[:, col]) < limit - 0.1).mean() > 0.05


def test_a_wrong_heading_gets_a_gradient_towards_the_right_one():
    truth = torch.tensor([[1.5, 0.0, 0.0, 0.0]])
    odom = torch.zeros(1, 2)
    target = CL.control(truth, odom)
    guess = torch.tensor([[1.5, 0.0, 0.0, 0.3]], requires_grad=True)  # the face turned 0.3 rad too far left
    CL.control_errors(guess, odom, target).sum().backward()
    assert guess.grad[0, 3] > 0  # a step against the gradient turns theta back towards 0
    assert float(CL.control_errors(truth, odom, target).sum()) == pytest.approx(0.0, abs=1e-6)


def test_the_control_loss_adds_its_weighted_error_to_the_pose_loss(tmp_path):
    data = write_toy_dataset(tmp_path / "toy.h5", sessions=2, frames=8, test=0)
    from follower.dataset import Dataset

    with Dataset(data) as ds:
        s = ds.sessions[0]
        batch = {k: torch.from_numpy(ds.read(s, k)) for k in ("image", "pose", "odom", "control")}
    batch = {k: v if k == "image" else v.float() for k, v in batch.items()}
    for head in ("cartesian", "polar"):
        model = T.models.build("m1", head).eval()
        with torch.no_grad():
            plain = T.sample_losses(model, "m1", batch)
            weighted = T.sample_losses(model, "m1", batch, CL.make_control_loss(2.5, "abs", batch["control"]))
            extra = CL.control_errors(model(batch["image"]), batch["odom"], batch["control"]).sum(dim=1)
        torch.testing.assert_close(weighted, plain + 2.5 * extra, atol=1e-4, rtol=1e-5)
        assert bool((extra > 0).all())


def test_the_r2_control_loss_is_the_sum_of_one_minus_r2():
    from follower.learn.metrics import r2

    pose, odom = random_poses(2000, seed=1)
    labels = torch.from_numpy(control(pose, odom)).float()
    rng = np.random.default_rng(2)
    guess = torch.from_numpy(pose + rng.normal(0, [0.3, 0.3, 0.1, 0.5], pose.shape).astype(np.float32))
    loss = CL.make_control_loss(1.0, "r2", labels)(guess, torch.from_numpy(odom), labels).mean()
    want = (1 - r2(labels.numpy(), CL.control(guess, torch.from_numpy(odom)).numpy())).sum()
    assert float(loss) == pytest.approx(want, rel=1e-4)
    assert 0.3 < want < 3.5  # a real error, not a vanishing one
    with pytest.raises(ValueError, match="control error"):
        CL.make_control_loss(1.0, "mse", labels)


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_a_bad_control_loss_weight_is_refused(bad):
    with pytest.raises(T.TrainError, match="control_loss"):
        T.TrainConfig(model="m1", data="d.h5", out="o", control_loss=bad)


def test_an_unknown_control_error_is_refused():
    with pytest.raises(T.TrainError, match="control_error"):
        T.TrainConfig(model="m1", data="d.h5", out="o", control_loss=1.0, control_error="l2")
    with pytest.raises(T.TrainError, match="needs a control_loss weight"):  # else it would do nothing
        T.TrainConfig(model="m1", data="d.h5", out="o", control_error="r2")


def test_the_control_loss_is_for_m1_only():
    for kind in ("m2", "m3"):
        with pytest.raises(T.TrainError, match="m1 only"):
            T.TrainConfig(model=kind, data="d.h5", out="o", control_loss=1.0)


def test_an_m1_trained_with_the_control_loss_says_so_in_its_policy(tmp_path):
    from follower.learn.export import export_policy

    data = write_toy_dataset(tmp_path / "toy.h5", sessions=3, frames=16, test=0)
    T.train(T.TrainConfig(model="m1", data=str(data), out=str(tmp_path / "r"), epochs_max=1, batch_size=16,
                          pose_head="polar", control_loss=0.5, control_error="r2"), progress=False, echo=None)
    assert "control loss x0.5 (r2)" in (tmp_path / "r" / "train.log").read_text()
    manifest = export_policy("A1", {"m1": tmp_path / "r"}, tmp_path / "a1", metrics=False, echo=lambda line: None)
    assert manifest.provenance.training["m1"].control_loss == 0.5
    assert manifest.provenance.training["m1"].control_error == "r2"
    assert "controller C's error on its pose" in (tmp_path / "a1" / "README.md").read_text()
