"""M1's view head: labels from the true bearing, the yaw-rate rule, the head appended to M1's graph without
touching its pose, the manifest that declares it (and refuses it when it lies), and A1 flying by it."""

from __future__ import annotations

import shutil
import tomllib

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from follower.cli import main  # noqa: E402
from follower.core.controller import control  # noqa: E402
from follower.core.mirror import mirror_averaged, mirror_images  # noqa: E402
from follower.core.view import VIEW_FIELDS, LastSeenSide, mirror_view, toward_unseen_head  # noqa: E402
from follower.learn import export as E  # noqa: E402
from follower.learn import train as T  # noqa: E402
from follower.dataset import Dataset, DatasetError  # noqa: E402
from follower.learn.from_onnx import load_from_policy  # noqa: E402
from follower.learn.toydata import write_toy_dataset  # noqa: E402
from follower.learn.view import ViewError, fit_view_head, mirror_labels, view_labels  # noqa: E402
from follower.policy.base import PolicyError  # noqa: E402
from follower.policy.manifest import MANIFEST, load_manifest, parse_manifest  # noqa: E402
from follower.policy.onnx import session  # noqa: E402
from follower.policy.registry import load_policy  # noqa: E402


def pose_at(bearing_deg: float, distance: float = 2.0) -> list[float]:
    b = np.radians(bearing_deg)
    return [distance * np.cos(b), distance * np.sin(b), 0.1, 0.0]


def test_labels_follow_the_true_bearing_beyond_half_the_field_of_view():
    pose = np.array([pose_at(b) for b in (0, 39, 41, -41, 170, -100)])
    assert view_labels(pose).tolist() == [0, 0, 1, 2, 1, 2]  # behind the drone: out on the nearer side
    assert mirror_labels(np.array([0, 1, 2])).tolist() == [0, 2, 1]
    assert mirror_view(np.array([[0.5, 0.3, 0.2]])).tolist() == [[0.5, 0.2, 0.3]]


def test_the_rule_turns_towards_an_unseen_head_and_keeps_the_other_commands():
    u = np.array([[0.3, -0.2, 0.1, 0.4]] * 4)
    view = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0.1, 0.4]])
    side = np.array([1.0, 1.0, -1.0, -1.0])
    out = toward_unseen_head(u, view, side, rate=1.8, ax_scale=0.25)
    np.testing.assert_allclose(out[:, 1:3], u[:, 1:3])
    np.testing.assert_allclose(out[:, 0], [0.3, 0.3 * 0.25, 0.3 * 0.25, 0.3 * (0.5 + 0.5 * 0.25)])
    np.testing.assert_allclose(out[:, 3], [0.4, 1.8, -1.8, 0.5 * 0.4 - 0.5 * 1.8])
    np.testing.assert_allclose(toward_unseen_head(u, view, side, rate=1.8)[:, 0], u[:, 0])  # by default C's
    assert u[1, 3] == 0.4  # the input is not changed in place
    with pytest.raises(ValueError, match="view must have shape"):
        toward_unseen_head(u, view[:, :2], side, rate=1.8)


def test_the_side_is_where_the_head_was_last_seen_clearly_across_batches():
    seen = LastSeenSide(confidence=0.9, bearing_deg=20)
    clear, unsure, out_right = [0.95, 0.03, 0.02], [0.6, 0.3, 0.1], [0.05, 0.25, 0.7]
    # no sighting yet: the view head's own guess (right); a sighting near the axis does not count
    assert seen.update(np.array([out_right, clear]), np.array([pose_at(0), pose_at(5)])).tolist() == [-1, 1]
    assert seen.side == 0
    # seen clearly at +30 degrees, then unsure at -25, then out of view: it left on the left,
    # whatever the view head guesses for the frame itself
    side = seen.update(np.array([clear, unsure, out_right, out_right]),
                       np.array([pose_at(30), pose_at(-25), pose_at(-60), pose_at(-60)]))
    assert side.tolist() == [1, 1, 1, 1] and seen.side == 1
    assert seen.update(np.array([out_right]), np.array([pose_at(-60)])).tolist() == [1]  # the next batch remembers
    assert seen.update(np.array([clear]), np.array([pose_at(-35)])).tolist() == [-1]  # seen on the right now
    seen.reset()
    assert seen.side == 0 and seen.update(np.zeros((0, 3)), np.zeros((0, 4))).shape == (0,)


def test_mirror_averaging_swaps_the_mirrored_halfs_sides_back():
    frames = np.zeros((2, 60, 108, 3), np.uint8)
    frames[0, :, :10] = 255  # bright on the left: "out left" on the frame, "out right" on its mirror

    def m1(images):  # a real estimate: the side of the bright columns
        left = images[:, :, :54].mean(axis=(1, 2, 3)) > images[:, :, 54:].mean(axis=(1, 2, 3))
        view = np.where(left[:, None], [[0.2, 0.8, 0.0]], [[1.0, 0.0, 0.0]])
        return {"pose": np.tile([[2.0, 0.0, 0.0, 0.0]], (len(images), 1)), "view": view}

    out = mirror_averaged(m1, frames)
    # the frame says left (0.8); its mirror says "in view", which stays in view
    np.testing.assert_allclose(out["view"], [[0.6, 0.4, 0.0], [1.0, 0.0, 0.0]])
    assert m1(mirror_images(frames))["view"][0].tolist() == [1.0, 0.0, 0.0]


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    root = tmp_path_factory.mktemp("view")
    data = write_toy_dataset(root / "toy.h5", sessions=4, frames=24, test=1)
    wide = write_toy_dataset(root / "wide.h5", sessions=5, frames=60, test=0, seed=3, wide=True)
    T.train(T.TrainConfig(model="m1", data=str(data), out=str(root / "m1"), epochs_max=1, batch_size=16),
            progress=False, echo=None)
    a1 = root / "a1"
    E.export_policy("A1", {"m1": root / "m1"}, a1, metrics=False, echo=lambda m: None)
    a1_view = root / "a1-view"
    lines = []
    fit_view_head(a1, a1_view, data=wide, val_users=1, echo=lambda *a, **k: lines.append(" ".join(map(str, a))))
    return root, wide, a1, a1_view, lines


def frames_of(data, n=16):
    with Dataset(data) as ds:
        return ds.read(ds.sessions[0], "image")[:n]


def test_the_view_policy_declares_its_head_and_keeps_m1s_pose_bit_for_bit(policies):
    root, wide, a1, a1_view, lines = policies
    m, source = load_manifest(a1_view), load_manifest(a1)
    out = m.models["m1"].outputs
    assert list(out) == ["pose", "view"] and out["view"].shape == ["N", 3] and out["view"].fields == list(VIEW_FIELDS)
    v = m.view
    assert v.source_sha256 == source.models["m1"].sha256 and v.bearing_limit_deg == 40.0
    assert v.train_users == 4 and v.val_users == 1 and v.val_frames == 60 and v.hidden in (0, 64)
    assert 0 < v.val_out_of_view < 1 and set(v.val_r2) == set(v.val_r2_without) == {"ax", "ay", "vz", "wz"}
    # only ax and wz can change; ay and vz are controller C's on the same poses
    assert all(v.val_r2[k] == v.val_r2_without[k] for k in ("ay", "vz")) and v.ax_scale in (0, 0.25, 0.5, 1)
    assert v.seen_confidence in (0.5, 0.8, 0.9) and v.seen_bearing_deg in (0, 10, 20, 30)
    assert 0.5 < v.turn_rate <= 2.0  # C's |wz| beyond 40 degrees: between 40 deg / tau and w_max
    assert m.controller == source.controller and m.metrics is None
    assert any("hidden 0" in line for line in lines) and any("hidden 64" in line for line in lines)
    assert "## View head" in (a1_view / "README.md").read_text()

    images = frames_of(wide)
    old = session(a1 / "m1.onnx").run(["pose"], {"image": images})[0]
    pose, view = session(a1_view / "m1.onnx").run(["pose", "view"], {"image": images})
    assert np.array_equal(old, pose)
    assert view.shape == (16, 3) and np.all(view >= 0) and np.allclose(view.sum(axis=1), 1, atol=1e-6)


def test_a1_flies_the_rule_on_the_view_m1_gives(policies):
    root, wide, a1, a1_view, _ = policies
    policy = load_policy(a1_view)
    images = frames_of(wide)
    with Dataset(wide) as ds:
        odom = ds.read(ds.sessions[0], "odom")[:16]
    out = policy.infer(images, odom)
    raw = session(a1_view / "m1.onnx").run(["pose", "view"], {"image": images})
    np.testing.assert_allclose(out.pose, raw[0], atol=1e-6)  # this toy policy does not mirror-average
    params, v = policy.controller_params(), policy.manifest.view
    side = LastSeenSide(v.seen_confidence, v.seen_bearing_deg).update(raw[1], raw[0])
    expected = toward_unseen_head(control(policy.guarded_pose(out.pose), odom, **params), raw[1], side, rate=v.turn_rate, ax_scale=v.ax_scale)
    np.testing.assert_allclose(out.control, expected, atol=1e-9)
    np.testing.assert_allclose(out.view, raw[1], atol=1e-6)
    # frame by frame, as the daemon flies it, the same commands: the memory carries across steps
    policy.reset()
    steps = [policy.step(image, o) for image, o in zip(images, odom)]
    assert steps[0].view.shape == (3,)
    np.testing.assert_allclose([s.control for s in steps], out.control, atol=1e-5)
    # the console lowers w_max: the turn towards an unseen head obeys it too
    policy.configure_controller({**params, "w_max": 0.5})
    assert np.all(np.abs(policy.infer(images, odom).control[:, 3]) <= 0.5 + 1e-6)  # float32 probabilities


def test_training_and_export_read_the_m1_beside_its_view_head(policies, tmp_path):
    root, wide, a1, a1_view, _ = policies
    model, record = load_from_policy(a1_view)  # `follower train --init` from the view policy
    images = frames_of(wide, 4)
    with torch.no_grad():
        ours = model(torch.from_numpy(images)).numpy()
    np.testing.assert_allclose(ours, session(a1_view / "m1.onnx").run(["pose"], {"image": images})[0], atol=1e-5)
    # an A1 exported from the view policy's M1 keeps the file and its head
    m = E.export_policy("A1", {"m1": a1_view}, tmp_path / "again", data=wide, metrics=False, echo=lambda *a: None)
    assert "view" in m.models["m1"].outputs and m.view == load_manifest(a1_view).view


def test_a_manifest_that_lies_about_the_view_head_is_refused(policies, tmp_path):
    root, wide, a1, a1_view, _ = policies
    good = tomllib.loads((a1_view / MANIFEST).read_text())

    def refused(change, match):
        data = tomllib.loads((a1_view / MANIFEST).read_text())
        change(data)
        with pytest.raises(PolicyError, match=match):
            parse_manifest(data)

    parse_manifest(good)
    refused(lambda d: d.pop("view"), "one needs the other")
    refused(lambda d: d["models"]["m1"]["outputs"].pop("view"), "one needs the other")
    refused(lambda d: d["view"].update(turn_rate=-1.0), "turn_rate")
    # the contract: shape and fields of the optional output, and no other extra output
    folder = tmp_path / "bad"
    for change, match in (
        (lambda d: d["models"]["m1"]["outputs"]["view"].update(shape=["N", 2]), "needs \\[N, 3\\]"),
        (lambda d: d["models"]["m1"]["outputs"]["view"].update(fields=["in", "left", "right"]), "fields"),
        (lambda d: d["models"]["m1"]["outputs"].update(extra={"shape": ["N", 1], "dtype": "float32"}), "may have"),
    ):
        shutil.rmtree(folder, ignore_errors=True)
        shutil.copytree(a1_view, folder)
        data = tomllib.loads((folder / MANIFEST).read_text())
        change(data)
        from follower.policy.manifest import write_manifest

        with pytest.raises(PolicyError, match=match):
            write_manifest(parse_manifest(data), folder)
            load_manifest(folder)
    # the graph without the head, the manifest with it: the file check refuses
    shutil.rmtree(folder)
    shutil.copytree(a1_view, folder)
    shutil.copyfile(a1 / "m1.onnx", folder / "m1.onnx")
    data = tomllib.loads((folder / MANIFEST).read_text())
    data["models"]["m1"]["sha256"] = load_manifest(a1).models["m1"].sha256
    from follower.policy.manifest import write_manifest

    write_manifest(parse_manifest(data), folder)
    with pytest.raises(PolicyError, match="outputs are \\['pose'\\], the manifest declares \\['pose', 'view'\\]"):
        load_manifest(folder)


def test_the_command_refuses_what_it_cannot_fit_on(policies, tmp_path, capsys):
    root, wide, a1, a1_view, _ = policies
    assert main(["view-head", str(a1_view), "--data", str(wide), "--out", str(tmp_path / "x")]) == 2
    assert "has a view head already" in capsys.readouterr().err
    from follower.dataset import write_dataset
    from follower.learn.toydata import toy_session

    test_set = write_dataset(tmp_path / "t.h5", [toy_session(f"s{i}", 8, i, wide=True) for i in range(2)],
                             {"generator": "follower.sim.acquire", "seed": 9001})  # as the standard test set's
    with pytest.raises(DatasetError, match="standard unseen-user test set"):  # CombinedDataset's refusal
        fit_view_head(a1, tmp_path / "y", data=test_set, val_users=0)


def test_quantizing_keeps_both_final_dense_layers_float_and_the_head_working(policies):
    pytest.importorskip("onnxruntime.quantization")
    import onnx

    from follower.learn.quantize import float_layers, quantize_policy

    root, wide, a1, a1_view, _ = policies
    keep = float_layers(a1_view / "m1.onnx")
    graph = onnx.load(str(a1_view / "m1.onnx")).graph
    gemms = [n.name for n in graph.node if n.op_type == "Gemm"]
    pose_last = [g for g in gemms if not g.startswith("/view/")][-1]
    view_last = [g for g in gemms if g.startswith("/view/")][-1]
    assert pose_last in keep and view_last in keep
    assert not any(g in keep for g in gemms if g not in (pose_last, view_last))  # the hidden layers are int8
    int8 = quantize_policy(a1_view, root / "a1-view-int8", calibration=wide, frames=32, echo=lambda m: None)
    assert int8.view == load_manifest(a1_view).view and int8.models["m1"].precision == "int8"
    out = load_policy(root / "a1-view-int8").infer(frames_of(wide), np.zeros((16, 2), np.float32))
    assert out.view.shape == (16, 3) and np.allclose(out.view.sum(axis=1), 1, atol=1e-5)


def test_offline_evaluation_starts_each_user_with_a_fresh_memory(policies):
    from follower.learn.evaluation import evaluate
    from follower.learn import metrics as M

    root, wide, a1, a1_view, _ = policies
    ev = evaluate(wide, [a1_view], split_name="all", progress=False)
    policy = load_policy(a1_view)
    with Dataset(wide) as ds:
        for s in ds.sessions:
            policy.reset()
            u = policy.infer(ds.read(s, "image"), ds.read(s, "odom")).control
            expected = M.per_variable(M.r2(ds.read(s, "control"), u))
            assert ev.per_session["A1"][s] == pytest.approx(expected, abs=1e-9)


def test_several_files_hold_out_the_first_ones_users_and_fit_on_all_the_others(policies, tmp_path):
    root, wide, a1, a1_view, _ = policies
    more = write_toy_dataset(tmp_path / "more.h5", sessions=3, frames=40, test=0, seed=4, wide=True)
    m = fit_view_head(a1, tmp_path / "two", data=[wide, more], val_users=1, echo=lambda *a, **k: None)
    assert m.view.train_users == 4 + 3 and m.view.val_users == 1 and m.view.val_frames == 60
    assert m.view.dataset == f"{wide} + {more}" and m.view.dataset_sha256 != load_manifest(a1_view).view.dataset_sha256


def test_a_head_on_the_feature_maps_bands_keeps_the_pose_too(policies, tmp_path):
    root, wide, a1, a1_view, _ = policies
    m = fit_view_head(a1, tmp_path / "bands", data=wide, val_users=1, features="bands", echo=lambda *a, **k: None)
    assert m.view.features == "bands" and "three vertical bands" in (tmp_path / "bands" / "README.md").read_text()
    images = frames_of(wide)
    pose, view = session(tmp_path / "bands" / "m1.onnx").run(["pose", "view"], {"image": images})
    assert np.array_equal(pose, session(a1 / "m1.onnx").run(["pose"], {"image": images})[0])
    assert view.shape == (16, 3) and np.allclose(view.sum(axis=1), 1, atol=1e-6)
    with pytest.raises(ViewError, match="features must be one of"):
        fit_view_head(a1, tmp_path / "x", data=wide, features="columns")


def test_without_held_out_users_the_head_takes_the_shipped_choices_and_says_so(policies, tmp_path):
    root, wide, a1, a1_view, _ = policies
    v = fit_view_head(a1, tmp_path / "noval", data=wide, val_users=0, echo=lambda *a, **k: None).view
    assert (v.seen_confidence, v.seen_bearing_deg, v.ax_scale) == (0.9, 0.0, 1.0) and v.hidden == 0
    assert v.val_users == 0 and v.val_r2 == {} and v.val_accuracy is None
    assert "held-out users" not in (tmp_path / "noval" / "README.md").read_text().split("## View head")[1].split("##")[0]
