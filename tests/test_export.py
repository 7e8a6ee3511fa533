"""Export: ONNX parity with PyTorch on real frames, the policy folder, and manifests that lie are refused."""

from __future__ import annotations

import re
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from follower.cli import main  # noqa: E402
from follower.learn import export as E  # noqa: E402
from follower.learn import train as T  # noqa: E402
from follower.dataset import Dataset  # noqa: E402
from follower.learn.toydata import write_toy_dataset  # noqa: E402
from follower.policy.base import PolicyError  # noqa: E402
from follower.files import sha256_file  # noqa: E402
from follower.policy.manifest import check_onnx, load_manifest, parse_manifest, to_toml  # noqa: E402


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    data = write_toy_dataset(root / "toy.h5", sessions=3, frames=24, test=1)
    out = {}
    for kind in ("m1", "m3"):
        cfg = T.TrainConfig(model=kind, data=str(data), out=str(root / kind), epochs_max=1, batch_size=16)
        T.train(cfg, progress=False, echo=None)
        out[kind] = root / kind
    return root, data, out


@pytest.fixture(scope="module")
def a3(runs):
    root, data, r = runs
    lines = []
    manifest = E.export_policy("A3", {"m1": r["m1"], "m3": r["m3"]}, root / "policies" / "a3", echo=lines.append)
    return root / "policies" / "a3", manifest, lines


def test_a3_folder_holds_both_models_a_manifest_and_a_card(a3, runs):
    folder, manifest, lines = a3
    assert sorted(p.name for p in folder.iterdir()) == ["README.md", "m1.onnx", "m3.onnx", "policy.toml"]
    assert manifest.approach == "A3" and set(manifest.models) == {"m1", "m3"} and manifest.controller is None
    assert manifest.models["m1"].parameters == 1_334_404 and manifest.models["m3"].parameters == 35_204
    assert manifest.input.resize == "area" and manifest.input.layout == "NHWC" and "255" in manifest.input.scaling
    assert manifest.provenance.training["m1"].train_size > 0 and len(manifest.provenance.dataset_sha256) == 64
    assert set(manifest.metrics.r2) == {"ax", "ay", "vz", "wz"} and manifest.metrics.frames == 24
    assert set(manifest.metrics.pose_r2) == {"x", "y", "z", "theta", "range"}
    # the distances M1 trained on, measured on its training file, bound the range A3 acts on
    guard = manifest.range_guard
    assert guard is not None and 0 < guard.min_m < guard.max_m and str(runs[1]) in guard.source
    assert "## Range guard" in (folder / "README.md").read_text()
    # the parity figures were printed and are within tolerance
    diffs = [float(m.group(1)) for line in lines if (m := re.search(r"max \|diff\| = (\S+)", line))]
    assert len(diffs) == 2 and max(diffs) < 1e-4
    card = (folder / "README.md").read_text()
    assert "R²" in card and "0.88" in card and manifest.provenance.dataset_sha256 in card
    # the weights are inside the ONNX files (no external data beside them), opset >= 17
    import onnx

    model = onnx.load(str(folder / "m1.onnx"))
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    assert all(t.data_location != onnx.TensorProto.EXTERNAL for t in model.graph.initializer)


def test_onnx_matches_pytorch_on_real_frames_with_a_dynamic_batch(a3, runs):
    folder, manifest, _ = a3
    root, data, r = runs
    model, _ = T.load_trained(r["m1"])
    with Dataset(data) as ds:
        image = ds.read(ds.sessions[0], "image")[:5]
    session = ort.InferenceSession(str(folder / "m1.onnx"), providers=["CPUExecutionProvider"])
    for n in (1, 5):
        got = session.run(["pose"], {"image": image[:n]})[0]
        with torch.no_grad():
            ref = model(torch.from_numpy(image[:n])).numpy()
        assert got.shape == (n, 4) and np.max(np.abs(got - ref)) < 1e-4


def test_export_command_a1_writes_the_controller(runs, tmp_path, capsys):
    root, data, r = runs
    out = tmp_path / "a1"
    assert main(["export", str(r["m1"]), "--out", str(out), "--name", "demo-a1", "--no-metrics"]) == 0
    m = load_manifest(out)
    assert m.name == "demo-a1" and m.approach == "A1" and m.controller.distance == 1.5 and m.metrics is None
    assert "max |diff|" in capsys.readouterr().out
    # refused: an approach without its models
    assert main(["export", "--approach", "A3", "--m1", str(r["m1"]), "--out", str(tmp_path / "x")]) == 2
    assert "missing ['m3']" in capsys.readouterr().err


def test_export_evaluates_on_a_file_of_unseen_users_with_the_spread(runs, tmp_path):
    root, data, r = runs
    users = write_toy_dataset(tmp_path / "users.h5", sessions=3, frames=16, test=0, seed=9)
    manifest = E.export_policy("A1", {"m1": r["m1"]}, tmp_path / "a1", test_data=users, echo=lambda m: None)
    mt = manifest.metrics
    assert mt.split == "unseen users" and mt.users == 3 and mt.frames == 48 and mt.data == str(users)
    for v in ("ax", "ay", "vz", "wz"):
        assert mt.r2_worst[v] <= mt.r2_median[v]  # the worst user is no better than the median one
    assert set(mt.pose_r2_worst) == {"x", "y", "z", "theta", "range"}
    card = (tmp_path / "a1" / "README.md").read_text()
    assert "On 3 unseen users" in card and "worst user" in card


def _copy(folder, tmp_path):
    dst = tmp_path / "p"
    shutil.copytree(folder, dst)
    return dst


def _edit(folder, old, new):
    path = folder / "policy.toml"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def test_missing_onnx_file_is_refused(a3, tmp_path):
    p = _copy(a3[0], tmp_path)
    (p / "m3.onnx").unlink()
    with pytest.raises(PolicyError, match=r"m3\.onnx: no such file \(models\.m3\.file"):
        load_manifest(p)


def test_changed_onnx_file_is_refused_by_its_sha256(a3, tmp_path):
    p = _copy(a3[0], tmp_path)
    with open(p / "m1.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(PolicyError, match=r"m1\.onnx: sha256 is [0-9a-f]{64}, .*policy\.toml says"):
        load_manifest(p)


def test_wrong_input_shape_in_the_manifest_is_refused(a3, tmp_path):
    p = _copy(a3[0], tmp_path)
    _edit(p, 'shape = ["N", 60, 108, 3]', 'shape = ["N", 3, 60, 108]')
    with pytest.raises(PolicyError, match=r"models\.m1\.inputs\.image has shape \[N, 3, 60, 108\], role m1 needs"):
        load_manifest(p)


def test_graph_that_differs_from_the_manifest_is_refused(a3, tmp_path):
    p = _copy(a3[0], tmp_path)
    # m1.onnx replaced by another graph (M3's), its sha256 updated: the graph's inputs give it away
    shutil.copy(p / "m3.onnx", p / "m1.onnx")
    m = load_manifest(a3[0])
    _edit(p, m.models["m1"].sha256, sha256_file(p / "m1.onnx"))
    with pytest.raises(PolicyError, match=r"m1\.onnx: the graph's inputs are \['pose', 'odom'\], the manifest declares \['image'\]"):
        load_manifest(p)
    # a declared shape the graph does not have
    entry = m.models["m3"].model_copy(update={"inputs": {
        "pose": m.models["m3"].inputs["pose"].model_copy(update={"shape": ["N", 5]}),
        "odom": m.models["m3"].inputs["odom"]}})
    with pytest.raises(PolicyError, match=r"input 'pose' has shape \[N, 4\] in the graph, the manifest declares \[N, 5\]"):
        check_onnx(a3[0] / "m3.onnx", entry)
    # a dtype the graph does not have
    entry = m.models["m3"].model_copy(update={"inputs": {
        "pose": m.models["m3"].inputs["pose"].model_copy(update={"dtype": "uint8"}),
        "odom": m.models["m3"].inputs["odom"]}})
    with pytest.raises(PolicyError, match=r"input 'pose' has dtype float32 in the graph, the manifest declares uint8"):
        check_onnx(a3[0] / "m3.onnx", entry)


def test_manifest_schema_refusals(a3, tmp_path):
    data = tomllib.loads((a3[0] / "policy.toml").read_text())
    with pytest.raises(PolicyError, match="unknown key 'colour'"):
        parse_manifest({**data, "colour": "rgb"})
    with pytest.raises(PolicyError, match=r"approach A3 needs models \['m1', 'm3'\]"):
        parse_manifest({**data, "models": {"m1": data["models"]["m1"]}})
    with pytest.raises(PolicyError, match=r"\[controller\] is required for A1"):
        parse_manifest({**data, "approach": "A1", "models": {"m1": data["models"]["m1"]}})
    with pytest.raises(PolicyError, match="no such file"):
        load_manifest(tmp_path)
    # the writer round-trips
    m = load_manifest(a3[0])
    assert parse_manifest(tomllib.loads(to_toml(m))).model_dump() == m.model_dump()


def test_the_policy_runtime_loads_the_exported_folder(a3):
    registry = pytest.importorskip("follower.policy.registry")
    policy = registry.load_policy(a3[0])
    out = policy.step(np.full((60, 108, 3), 100, np.uint8), (0.1, -0.2))
    assert out.control.shape == (4,) and np.all(np.isfinite(out.control)) and out.pose.shape == (4,)


def test_subnormal_weights_are_flushed_to_zero_without_changing_the_outputs(tmp_path):
    import onnx
    from onnx import numpy_helper

    from follower.learn import models
    from follower.policy.onnx import session

    torch.manual_seed(0)
    model = models.build("m2").eval()
    with torch.no_grad():  # what weight decay leaves behind in dead filters
        model.backbone.stem.weight[:8] = 1e-40
    path = E.export_onnx(model, "m2", tmp_path / "m2.onnx")
    tiny = np.finfo(np.float32).tiny
    weights = [numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer]
    assert not any(((w != 0) & (np.abs(w) < tiny)).any() for w in weights if w.dtype == np.float32)
    image = np.random.default_rng(0).integers(0, 256, (4, 60, 108, 3), dtype=np.uint8)
    odom = np.zeros((4, 2), np.float32)
    with torch.no_grad():
        expected = model(torch.from_numpy(image), torch.from_numpy(odom)).numpy()
    got = session(path).run(None, {"image": image, "odom": odom})[0]
    np.testing.assert_allclose(got, expected, atol=1e-5)
    assert E.flush_subnormals(path) == 0  # nothing left to flush


def test_a_mirror_averaged_policy_averages_m1_on_the_frame_and_its_mirror(runs, a3, tmp_path):
    """With mirror_average, A1's and A3's pose is the mean of M1 on the frame and of M1 on the mirrored
    frame with y and theta negated back, and their controls follow from that pose; the card says so."""
    from follower.core.controller import control
    from follower.core.mirror import average_poses, mirror
    from follower.policy.registry import load_policy

    root, data, r = runs
    users = write_toy_dataset(tmp_path / "users.h5", sessions=2, frames=12, test=0, seed=4)
    E.export_policy("A1", {"m1": r["m1"]}, tmp_path / "a1m", test_data=users, mirror_average=True, echo=lambda m: None)
    E.export_policy("A3", {"m1": r["m1"], "m3": r["m3"]}, tmp_path / "a3m", mirror_average=True, metrics=False,
                    echo=lambda m: None)
    plain_a1 = load_policy(E.export_policy("A1", {"m1": r["m1"]}, tmp_path / "a1", metrics=False, echo=lambda m: None).folder)
    a1, a3m, plain_a3 = load_policy(tmp_path / "a1m"), load_policy(tmp_path / "a3m"), load_policy(a3[0])
    assert a1.manifest.mirror_average and not plain_a1.manifest.mirror_average
    with Dataset(users) as ds:
        images, odom = ds.read("s00", "image"), ds.read("s00", "odom")
    m1 = plain_a1.models["m1"]
    here = m1.run(image=images)["pose"].astype(np.float64)
    there = mirror(m1.run(image=images[:, :, ::-1].copy())["pose"].astype(np.float64), "pose")
    expected = average_poses(here, there)
    assert np.abs(expected - here).max() > 1e-3  # the mirror changes the answer: the test can tell
    np.testing.assert_allclose(a1.infer(images, odom).pose, expected, atol=1e-5)
    # the control follows from that pose, its range within the distances M1 trained on (the range guard)
    np.testing.assert_allclose(a1.infer(images, odom).control, control(a1.guarded_pose(expected), odom.astype(np.float64)), atol=1e-5)
    np.testing.assert_allclose(plain_a1.infer(images, odom).pose, here, atol=1e-6)
    from follower.learn.from_onnx import onnx_pose_predictions  # what an M3 learns from (--pose-from)

    np.testing.assert_allclose(onnx_pose_predictions(a1.folder / "m1.onnx", images, mirror_average=True), expected, atol=1e-5)
    u3 = a3m.models["m3"].run(pose=a3m.guarded_pose(expected).astype(np.float32), odom=odom)["control"]
    np.testing.assert_allclose(a3m.infer(images, odom).control, u3, atol=1e-5)
    assert not np.allclose(plain_a3.infer(images, odom).control, u3, atol=1e-4)
    step = a1.step(images[0], odom[0])  # the tick's single frame: M1 on a batch of two
    np.testing.assert_allclose(step.pose, expected[0], atol=1e-5)
    assert "## Mirror averaging" in (tmp_path / "a1m" / "README.md").read_text()
    assert "Mirror averaging" not in (tmp_path / "a1" / "README.md").read_text()
    text = (tmp_path / "a1m" / "policy.toml").read_text()
    assert "mirror_average = true" in text
    a3 = tomllib.loads((Path(__file__).resolve().parents[1] / "policies" / "a3" / "policy.toml").read_text())
    assert parse_manifest({k: v for k, v in a3.items() if k != "mirror_average"}).mirror_average is False  # as before the option


def test_the_mirror_negates_y_theta_vy_ay_wz_and_averages_theta_as_a_direction():
    from follower.core.mirror import average_poses, mirror, mirror_images

    pose = np.array([[1.5, 0.2, -0.1, 0.4]])
    np.testing.assert_array_equal(mirror(pose, "pose"), [[1.5, -0.2, -0.1, -0.4]])
    np.testing.assert_array_equal(mirror(np.array([0.3, 0.5]), "odom"), [0.3, -0.5])
    np.testing.assert_array_equal(mirror(np.array([1.0, 2.0, 3.0, 4.0]), "control"), [1.0, -2.0, 3.0, -4.0])
    np.testing.assert_array_equal(mirror(mirror(pose, "pose"), "pose"), pose)
    a, b = np.array([[1.0, 0.0, 0.0, 3.1]]), np.array([[2.0, 1.0, 0.0, -3.1]])
    mean = average_poses(a, b)
    np.testing.assert_allclose(mean[0, :3], [1.5, 0.5, 0.0])
    assert abs(abs(mean[0, 3]) - np.pi) < 1e-9  # not 0: 3.1 and -3.1 rad point almost the same way
    images = np.arange(2 * 2 * 3 * 3).reshape(2, 2, 3, 3)
    np.testing.assert_array_equal(mirror_images(images)[:, :, 0], images[:, :, 2])


def test_remeasure_rewrites_the_metrics_and_card_on_new_users_and_leaves_the_models(runs, tmp_path):
    from follower.cli import main

    root, data, r = runs
    first = write_toy_dataset(tmp_path / "first.h5", sessions=2, frames=12, test=0, seed=4)
    second = write_toy_dataset(tmp_path / "second.h5", sessions=3, frames=10, test=0, seed=8)
    folder = tmp_path / "a1"
    before = E.export_policy("A1", {"m1": r["m1"]}, folder, test_data=first, echo=lambda m: None)
    onnx_bytes = (folder / "m1.onnx").read_bytes()
    assert before.metrics.users == 2 and before.metrics.data == str(first)
    after = E.remeasure(folder, second, echo=lambda m: None)
    assert after.metrics.users == 3 and after.metrics.data == str(second) and after.metrics.frames == 30
    assert after.metrics.r2 != before.metrics.r2
    assert (folder / "m1.onnx").read_bytes() == onnx_bytes and after.models == before.models
    assert str(second) in (folder / "README.md").read_text()
    assert not (tmp_path / "a1.partial").exists()
    assert main(["remeasure", str(tmp_path / "nothing"), "--test-data", str(second)]) == 2
