"""M1's view head: is the head in the camera's view, or out of it to the left or right?

    follower view-head policies/a1 --data data/view-120.h5 --out runs/a1-view [--test-data data/test-users.h5]

A small classifier on the features M1 already computes (the backbone's 256 pooled features, the input
of its first dense layer, or its last feature map averaged over three vertical bands: add_features),
fitted here and appended to M1's ONNX graph as a second output, `view`
(N, 3) = VIEW_FIELDS (follower.core.view). M1's own nodes and weights are not touched, so its pose
is what it was, bit for bit; the head costs at most 50k multiply-adds a frame (0.05 % of M1). A1 then
turns towards a head out of view, on the side where it was last seen clearly, instead of trusting
M1's guess of where it is (follower.core.view).

Labels come from the true pose: out of view where the head's bearing atan2(y, x) is beyond half the
camera's horizontal field of view, left where it is positive. The fit uses frames of users M1 never
trained on (a file of its own, or any file that is not the standard test set), so that the features it
learns from look like the ones M1 computes for a new person in flight; every frame near or beyond the
edge of the view, a random tenth of the others (weighted back), each also mirrored with its label's
sides swapped. Users are held out (`val_users` of the first file; the shipped head, 60): the
candidates (logistic regression, or one hidden layer; what counts as a clear sighting; how far to
trust M1's range out of view) are compared by A1's R² on them, and the manifest's [view] records what
they showed. Twelve held-out users were too few to choose on: they scored A1's wz 0.957 where 60
others scored the same head 0.859 (docs/learning.md).
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from pathlib import Path

import numpy as np

from follower.core.camera import CAMERA_HFOV_DEG
from follower.core.controller import control as controller_c
from follower.core.mirror import average_mirrored, mirror_images
from follower.core.types import CONTROL_FIELDS
from follower.core.view import VIEW_FIELDS, LastSeenSide, toward_unseen_head
from follower.dataset import CombinedDataset, split
from follower.learn.from_onnx import VIEW_SCOPE
from follower.learn.metrics import r2
from follower.learn.train import data_digests, git_commit
from follower.policy.base import PolicyError
from follower.files import sha256_file
from follower.policy.manifest import TensorSpec, ViewHead, load_manifest, parse_manifest, write_manifest
from follower.policy.onnx import session, session_options

BEARING_LIMIT_DEG = CAMERA_HFOV_DEG / 2  # beyond it the head is out of the image
NEAR_EDGE_DEG = 30.0  # every frame with the head beyond this bearing is fitted on, in view or not
KEEP = 0.1  # the fraction of the other frames fitted on (weighted by 1 / KEEP)
HIDDEN = (0, 64)  # the candidates: 0 = multinomial logistic regression, else one ReLU layer this wide
# A clear sighting (follower.core.view.LastSeenSide), chosen on the held-out users from this grid.
SEEN_CONFIDENCE = (0.5, 0.8, 0.9)
SEEN_BEARING_DEG = (0.0, 10.0, 20.0, 30.0)
AX_SCALES = (0.0, 0.25, 0.5, 1.0)  # and then C's forward acceleration out of view, times one of these
SEEN = (0.9, 0.0)  # without held-out users: the choice on the shipped A1's 60 (docs/learning.md)
VAL_USERS = 12
STEPS = 400  # full-batch Adam steps
BATCH = 256


class ViewError(Exception):
    """A view head that cannot be fitted or added; the message says why."""


def view_labels(pose: np.ndarray, limit_deg: float = BEARING_LIMIT_DEG) -> np.ndarray:
    """0 (in view), 1 (out to the left: bearing > limit) or 2 (out to the right) per pose (N, 4)."""
    bearing = np.degrees(np.arctan2(pose[:, 1], pose[:, 0]))
    return np.where(bearing > limit_deg, 1, np.where(bearing < -limit_deg, 2, 0)).astype(np.int64)


def mirror_labels(labels: np.ndarray) -> np.ndarray:
    """The labels of the mirrored frames: left and right swap."""
    return np.array([0, 2, 1])[labels]


FEATURES = ("pooled", "bands")


def add_features(model, kind: str = "pooled") -> str:
    """The name of the features the view head reads in M1's graph (adding the nodes that make them).

    "pooled": the input of M1's first dense layer, the backbone's 256 features averaged over its last
    feature map (4 x 7 cells for a 60 x 108 frame). "bands": that map averaged over three vertical
    bands instead (left, centre, right; 3 columns each, overlapping by one), 3 x 256 features, which
    keep where in the image the person is."""
    import onnx
    from onnx import helper

    if kind not in FEATURES:
        raise ViewError(f"features must be one of {list(FEATURES)}, got {kind!r}")
    graph = model.graph
    gemm = next((n for n in graph.node if n.op_type == "Gemm"), None)  # graph order is topological
    if gemm is None:
        raise ViewError("M1's graph has no dense layer (Gemm) to take features from")
    if kind == "pooled":
        return gemm.input[0]
    producer = {o: n for n in graph.node for o in n.output}
    pool = producer.get(gemm.input[0])
    if pool is None or pool.op_type not in ("ReduceMean", "GlobalAveragePool"):
        raise ViewError("M1's graph does not average its feature map into its first dense layer")
    feature_map = pool.input[0]
    shapes = {v.name: v for v in onnx.shape_inference.infer_shapes(model).graph.value_info}
    dims = [d.dim_value for d in shapes[feature_map].type.tensor_type.shape.dim] if feature_map in shapes else []
    if len(dims) != 4 or not all(dims[1:]):
        raise ViewError(f"M1's feature map {feature_map!r} has no static shape ({dims})")
    height, width = dims[2], dims[3]
    kernel = -(-width // 3)
    bands, features = f"{VIEW_SCOPE}bands", f"{VIEW_SCOPE}features"
    graph.node.extend([
        helper.make_node("AveragePool", [feature_map], [bands], name=f"{VIEW_SCOPE}AveragePool",
                         kernel_shape=[height, kernel], strides=[height, (width - kernel) // 2]),
        helper.make_node("Flatten", [bands], [features], name=f"{VIEW_SCOPE}Flatten", axis=1),
    ])
    return features


class _Features:
    """M1 through ONNX Runtime with its features exposed: pose and features for frames and their mirrors."""

    def __init__(self, path: Path, threads: int, kind: str = "pooled"):
        import onnx

        model = onnx.load(str(path))
        if any(o.name == "view" for o in model.graph.output):
            raise ViewError(f"{path}: M1 has a view head already; start from the M1 without one")
        self.tensor = add_features(model, kind)
        model.graph.output.append(onnx.helper.make_tensor_value_info(self.tensor, onnx.TensorProto.FLOAT, None))
        self.session = session(model.SerializeToString(), options=session_options(threads))

    def __call__(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(pose, features, pose of the mirror, features of the mirror) for uint8 frames (N, 60, 108, 3)."""
        out = [[], [], [], []]
        for i in range(0, len(images), BATCH):
            chunk = np.ascontiguousarray(images[i:i + BATCH])
            n = len(chunk)
            pose, feat = self.session.run(["pose", self.tensor], {"image": np.concatenate([chunk, mirror_images(chunk)])})
            for a, v in zip(out, (pose[:n], feat[:n], pose[n:], feat[n:])):
                a.append(v)
        return tuple(np.concatenate(a) for a in out)


def _sample(ds, sessions, rng) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per session, the frames fitted on (index) and their weights."""
    chosen = {}
    for s, index in sessions:
        pose = ds.read(s, "pose", index)
        bearing = np.degrees(np.abs(np.arctan2(pose[:, 1], pose[:, 0])))
        keep = (bearing > NEAR_EDGE_DEG) | (rng.random(len(index)) < KEEP)
        chosen[s] = (index[keep], np.where(bearing[keep] > NEAR_EDGE_DEG, 1.0, 1.0 / KEEP))
    return chosen


def _fit(features: np.ndarray, labels: np.ndarray, weights: np.ndarray, hidden: int, seed: int = 0):
    """A weighted softmax classifier on standardized features: (mean, std, [(W, b), ...]) as numpy."""
    import torch

    torch.manual_seed(seed)
    mean, std = features.mean(axis=0), features.std(axis=0) + 1e-6
    x = torch.from_numpy(((features - mean) / std).astype(np.float32))
    y = torch.from_numpy(labels)
    w = torch.from_numpy((weights / weights.mean()).astype(np.float32))
    k = len(VIEW_FIELDS)
    net = torch.nn.Linear(x.shape[1], k) if hidden == 0 else torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, k))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2 if hidden == 0 else 3e-3, weight_decay=1e-4)
    for _ in range(STEPS):
        opt.zero_grad()
        loss = (torch.nn.functional.cross_entropy(net(x), y, reduction="none") * w).mean()
        loss.backward()
        opt.step()
    layers = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    return mean, std, [(m.weight.detach().numpy().astype(np.float64), m.bias.detach().numpy().astype(np.float64))
                       for m in layers]


def _probabilities(head, features: np.ndarray) -> np.ndarray:
    """What the appended graph computes, in numpy (the check of the graph compares with it)."""
    mean, std, layers = head
    x = (features - mean) / std
    for i, (w, b) in enumerate(layers):
        x = x @ w.T + b
        if i < len(layers) - 1:
            x = np.maximum(x, 0)
    x = np.exp(x - x.max(axis=1, keepdims=True))
    return x / x.sum(axis=1, keepdims=True)


def append_head(src: Path, dst: Path, head, kind: str = "pooled") -> None:
    """M1's graph with the view head appended: standardization folded into the first layer, then
    Gemm (ReLU, Gemm) and Softmax to the new output `view` (N, 3). M1's nodes stay as they were."""
    import onnx
    from onnx import helper, numpy_helper

    model = onnx.load(str(src))
    graph = model.graph
    x = add_features(model, kind)
    mean, std, layers = head
    w0, b0 = layers[0]
    w0 = w0 / std[None, :]
    layers = [(w0, b0 - w0 @ mean)] + layers[1:]
    for i, (w, b) in enumerate(layers):
        wn, bn, yn = f"{VIEW_SCOPE}weight_{i}", f"{VIEW_SCOPE}bias_{i}", f"{VIEW_SCOPE}Gemm_{i}_output"
        graph.initializer.extend([numpy_helper.from_array(w.astype(np.float32), wn),
                                  numpy_helper.from_array(b.astype(np.float32), bn)])
        graph.node.append(helper.make_node("Gemm", [x, wn, bn], [yn], name=f"{VIEW_SCOPE}Gemm_{i}", transB=1))
        x = yn
        if i < len(layers) - 1:
            graph.node.append(helper.make_node("Relu", [x], [x + "_relu"], name=f"{VIEW_SCOPE}Relu_{i}"))
            x = x + "_relu"
    graph.node.append(helper.make_node("Softmax", [x], ["view"], name=f"{VIEW_SCOPE}Softmax", axis=1))
    batch = next(o for o in graph.output if o.name == "pose").type.tensor_type.shape.dim[0]
    out = helper.make_tensor_value_info("view", onnx.TensorProto.FLOAT, [batch.dim_param or batch.dim_value or "N", 3])
    graph.output.append(out)
    onnx.checker.check_model(model)
    onnx.save(model, str(dst))


def _r2(label: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    return {f: round(float(v), 4) for f, v in zip(CONTROL_FIELDS, r2(label, pred))}


def _source(src: Path, out: Path):
    """(manifest, M1 entry) of the policy a view head is added to; a ViewError where it cannot be."""
    try:
        manifest = load_manifest(src)
    except PolicyError as exc:
        raise ViewError(str(exc)) from None
    m1 = manifest.models.get("m1")
    if m1 is None:
        raise ViewError(f"{src} ({manifest.approach}) has no M1")
    if m1.precision != "fp32":
        raise ViewError(f"{src}: its M1 is {m1.precision}; add the view head to the fp32 policy, then quantize")
    if "view" in m1.outputs:
        raise ViewError(f"{src}: its M1 has a view head already")
    if out.resolve() == src.resolve():
        raise ViewError(f"--out {out} is the source policy itself; write to another folder")
    return manifest, m1


def _read_features(files: list[str], extract: "_Features", val_users: int, seed: int, echo):
    """(f, y, w, turn_rate, val, users): M1's features, view labels and weights of the sampled training
    frames and their mirrors; the mean |wz| of C out of view; per held-out user, what validation needs;
    how many users were fitted on."""
    rng = np.random.default_rng(seed)
    with CombinedDataset(files) as ds:  # refuses the standard test set
        sp = split(ds, val_mode="sessions", val_sessions=val_users, seed=seed)
        chosen = _sample(ds, sp.train, rng)
        rows = {"f": [], "y": [], "w": [], "wz": []}
        for n, (s, (index, weight)) in enumerate(chosen.items(), 1):
            _, f, _, fm = extract(ds.read(s, "image", index))
            y = view_labels(ds.read(s, "pose", index))
            rows["f"] += [f, fm]
            rows["y"] += [y, mirror_labels(y)]
            rows["w"] += [weight, weight]
            rows["wz"].append(np.abs(ds.read(s, "control", index)[:, 3])[y > 0])
            echo(f"\rfeatures: {n}/{len(chosen)} training users", end="")
        echo("")
        f, y, w = (np.concatenate(rows[k]) for k in ("f", "y", "w"))
        turn_rate = round(float(np.concatenate(rows["wz"]).mean()), 4)
        val = []
        for s, index in sp.val:
            pose, fv, pose_m, fv_m = extract(ds.read(s, "image", index))
            val.append({"pose": pose, "f": fv, "pose_m": pose_m, "f_m": fv_m, "true": ds.read(s, "pose", index),
                        "odom": ds.read(s, "odom", index), "control": ds.read(s, "control", index)})
    return f, y, w, turn_rate, val, len(chosen)


def _candidates(f, y, w, seed: int, evaluate, echo) -> dict:
    """(hidden, confidence, bearing) -> (head, validation figures) for each head size and sighting rule;
    with nothing to validate on (evaluate None), the first head size and the default sighting."""
    candidates = {}
    for hidden in HIDDEN:
        head = _fit(f, y, w, hidden, seed)
        if evaluate is None:
            candidates[(hidden, *SEEN)] = (head, None)
            break
        grid = {(c, b): evaluate(head, c, b) for c in SEEN_CONFIDENCE for b in SEEN_BEARING_DEG}
        candidates.update({(hidden, c, b): (head, r) for (c, b), r in grid.items()})
        r = next(iter(grid.values()))
        echo(f"hidden {hidden}: validation accuracy {r['accuracy']:.3f}, side right by the view head on "
             f"{r['side']:.1%} of the out-of-view frames; A1's wz R² by the last clear sighting (rows: in-view "
             f"probability at least, columns: |bearing| at least {list(SEEN_BEARING_DEG)} degrees)")
        for c in SEEN_CONFIDENCE:
            echo(f"  {c:.2f}: " + "  ".join(f"{grid[(c, b)]['r2']['wz']:.3f} ({grid[(c, b)]['seen_side']:.0%})"
                                            for b in SEEN_BEARING_DEG))
    return candidates


def fit_view_head(src: str | Path, out: str | Path, *, data, test_data: str | Path | None = None,
                  val_users: int = VAL_USERS, features: str = "pooled", seed: int = 0, threads: int | None = None,
                  name: str | None = None, echo=print):
    """Write policy `src` (an A1 or A3 with an fp32 M1) with a view head on its M1 to `out`; returns its
    manifest. `data`: a dataset file, or several (the first one's held-out users, every file's others
    fitted on: follower.dataset.CombinedDataset)."""
    import os

    src, out = Path(src), Path(out)
    files = [str(f) for f in ([data] if isinstance(data, (str, Path)) else data)]
    manifest, m1 = _source(src, out)
    threads = threads or os.cpu_count() or 1
    params = manifest.controller.model_dump() if manifest.controller is not None else {}
    started = time.monotonic()
    extract = _Features(src / m1.file, threads, features)
    f, y, w, turn_rate, val, n_users = _read_features(files, extract, val_users, seed, echo)
    data_sha = data_digests(files)[0]
    if not (y > 0).any():
        raise ViewError(f"{' + '.join(files)}: no training frame has the head out of view")
    echo(f"{len(f)} training rows (frames and mirrors) of {n_users} users, {np.mean(y > 0):.1%} out of view "
         f"(before weighting); turn rate {turn_rate} rad/s (mean |wz| of C out of view)")

    v = {k: np.concatenate([b[k] for b in val]) for k in val[0]} if val else None
    rate = min(turn_rate, params.get("w_max", math.inf))
    if v is not None:
        users = np.cumsum([0] + [len(b["pose"]) for b in val])  # each held-out user's rows
        pose = average_mirrored({"pose": v["pose"]}, {"pose": v["pose_m"]})["pose"] if manifest.mirror_average else v["pose"]
        base = controller_c(pose, v["odom"], **params)
        labels = view_labels(v["true"])
        out_frames, truth = labels > 0, np.where(labels == 1, 1.0, -1.0)
        without = _r2(v["control"], base)
        echo(f"validation ({len(val)} users, {len(labels)} frames, {np.mean(out_frames):.1%} out of view): "
             f"controller C alone R² " + " / ".join(f"{x:.3f}" for x in without.values()))

    def evaluate(head, confidence, bearing_deg, ax_scale=1.0):
        p = _probabilities(head, v["f"])
        if manifest.mirror_average:
            p = average_mirrored({"view": p}, {"view": _probabilities(head, v["f_m"])})["view"]
        side = np.concatenate([LastSeenSide(confidence, bearing_deg).update(p[a:b], pose[a:b])
                               for a, b in zip(users[:-1], users[1:])])
        return {"r2": _r2(v["control"], toward_unseen_head(base, p, side, rate=rate, ax_scale=ax_scale)),
                "accuracy": float(np.mean(p.argmax(axis=1) == labels)),
                "side": float(np.mean(np.sign(p[out_frames, 1] - p[out_frames, 2]) == truth[out_frames])),
                "seen_side": float(np.mean(side[out_frames] == truth[out_frames]))}

    candidates = _candidates(f, y, w, seed, evaluate if v is not None and out_frames.any() else None, echo)
    # The best yaw rate on the held-out users (to three decimals); where they tie, the first: the
    # simpler head, the looser sighting.
    key = max(candidates, key=lambda k: round(candidates[k][1]["r2"]["wz"], 3) if candidates[k][1] else 0)
    hidden, confidence, bearing_deg = key
    head, result = candidates[key]
    ax_scale = 1.0
    if result is not None:  # then the forward acceleration out of view: the best ax (the larger scale on a tie)
        scaled = {a: evaluate(head, confidence, bearing_deg, a) for a in AX_SCALES}
        echo("ax R² by ax_scale: " + ", ".join(f"{a:g}: {r['r2']['ax']:.3f}" for a, r in scaled.items()))
        ax_scale = max(scaled, key=lambda a: (round(scaled[a]["r2"]["ax"], 3), a))
        result = scaled[ax_scale]
        echo(f"chosen: hidden {hidden}, a clear sighting at in-view probability >= {confidence} and |bearing| >= "
             f"{bearing_deg} degrees, ax_scale {ax_scale:g}: A1 R² " + " / ".join(f"{x:.3f}" for x in result["r2"].values()))

    from follower.learn.export import _metrics, publish, staging

    with staging(out, source=src) as tmp:
        path = tmp / m1.file
        append_head(src / m1.file, path, head, features)
        _check(src / m1.file, path, head, extract)
        now = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
        view = ViewHead(
            turn_rate=turn_rate, ax_scale=ax_scale, seen_confidence=confidence, seen_bearing_deg=bearing_deg,
            bearing_limit_deg=BEARING_LIMIT_DEG, features=features, hidden=hidden, source_sha256=m1.sha256,
            dataset=" + ".join(files), dataset_sha256=data_sha, train_users=n_users, train_frames=len(f) // 2,
            val_users=len(val), val_frames=0 if v is None else len(v["pose"]),
            val_out_of_view=None if v is None else round(float(np.mean(labels > 0)), 4),
            val_accuracy=None if result is None else round(result["accuracy"], 4),
            val_side_accuracy=None if result is None else round(result["side"], 4),
            val_seen_side_accuracy=None if result is None else round(result["seen_side"], 4),
            val_r2={} if result is None else result["r2"], val_r2_without={} if v is None else without,
            commit=git_commit(), date=now)
        outputs = {**m1.outputs, "view": TensorSpec(shape=["N", 3], dtype="float32", fields=list(VIEW_FIELDS))}
        entry = m1.model_copy(update={"sha256": sha256_file(path), "outputs": outputs}).model_dump(mode="json", exclude_none=True)
        data_out = {**manifest.model_dump(mode="json", exclude_none=True), "name": name or out.name,
                    "models": {**manifest.model_dump(mode="json", exclude_none=True)["models"], "m1": entry},
                    "view": view.model_dump(mode="json", exclude_none=True), "metrics": None}
        result_manifest = parse_manifest(data_out, str(tmp / "policy.toml"))
        write_manifest(result_manifest, tmp)
        if test_data is not None:  # measured as the daemon runs it (follower experiments r2)
            metrics = _metrics(tmp, Path(test_data), manifest.approach, None, split_name="all")
            result_manifest = result_manifest.model_copy(update={"metrics": metrics})
            write_manifest(result_manifest, tmp)
            echo("test R²: " + ", ".join(f"{k} {x:.3f}" for k, x in metrics.r2.items()))
        publish(result_manifest, tmp, out)
    echo(f"{time.monotonic() - started:.0f} s")
    return load_manifest(out)


def _check(src: Path, dst: Path, head, extract: "_Features") -> None:
    """The new graph's pose is the old one's, and its view what the fitted head computes (on noise
    frames: this compares graphs, not accuracy)."""
    images = np.random.default_rng(1).integers(0, 256, (64, 60, 108, 3), dtype=np.uint8)
    old, new = session(src), session(dst)
    pose_old = old.run(["pose"], {"image": images})[0]
    pose_new, view = new.run(["pose", "view"], {"image": images})
    if not np.array_equal(pose_old, pose_new):
        raise ViewError(f"{dst}: the pose changed when the view head was added (max |diff| "
                        f"{np.abs(pose_old - pose_new).max():.3g})")
    f = extract(images)[1]
    diff = float(np.abs(view - _probabilities(head, f.astype(np.float64))).max())
    if not diff <= 1e-4:
        raise ViewError(f"{dst}: the graph's view differs from the fitted head by {diff:.3g}")
