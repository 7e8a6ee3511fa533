"""Trained runs -> a policy folder: ONNX files, policy.toml, and a model card (README.md).

    A1 = C(M1(image), odometry)   folder: m1.onnx, [controller] = follower.core.controller.ControllerParams()
    A2 = M2(image, odometry)      folder: m2.onnx
    A3 = M3(M1(image), odometry)  folder: m1.onnx, m3.onnx

Each model is exported with the input scaling inside the graph (uint8 NHWC images in; see
follower.learn.models), opset 18, a dynamic batch dimension "N", and its weights inside the file (the
TorchScript exporter, falling back to the dynamo exporter with external_data=False). Export
then checks ONNX Runtime against PyTorch (float32, eval mode) on real frames of the dataset, prints the
largest absolute difference and fails above 1e-4; and, unless told not to, evaluates the exported folder
on the dataset's test sessions exactly as the daemon would run it (follower.learn.evaluation: R² and RMSE
per control variable, M1's pose R², and the mean predictor) for the manifest's [metrics] and the card. The folder is written atomically
(built beside it, then renamed into place) and read back with follower.policy.manifest.load_manifest.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import shutil
import warnings
from pathlib import Path

import numpy as np
import torch

from follower.core.controller import ControllerParams
from follower.core.types import CONTROL_FIELDS
from follower.learn import models
from follower.dataset import Dataset
from follower.files import partial_path, sha256_file
from follower.learn.train import INPUTS, TARGET, git_commit, load_arrays, load_trained
from follower.policy.manifest import (
    ROLE_IO,
    ROLES,
    InputSpec,
    Manifest,
    Metrics,
    ModelEntry,
    Provenance,
    RangeGuard,
    TensorSpec,
    TrainingProvenance,
    load_manifest,
    parse_manifest,
    write_manifest,
)
from follower.policy.base import PolicyError
from follower.learn.evaluation import PAPER_R2
from follower.video.preprocess import RESIZE

OPSET = 18
TOLERANCE = 1e-4
DESCRIPTIONS = {
    "A1": "mediated: M1 estimates the head pose from the image, controller C computes the control",
    "A2": "end-to-end: M2 maps the image and odometry straight to the control",
    "A3": "mediated, learned controller: M1 estimates the head pose, M3 (MLP) maps pose and odometry to the control",
}


class ExportError(Exception):
    """An export that cannot be done or whose result disagrees with PyTorch; the message says why."""


def runs_from_args(approach: str | None, run: str | None, *, m1=None, m2=None, m3=None) -> tuple[str, dict[str, Path]]:
    """Which approach and which run folder per role, from the command line's forms."""
    given = {k: Path(v) for k, v in (("m1", m1), ("m2", m2), ("m3", m3)) if v}
    if run is not None:
        path = Path(run)
        try:
            _, record = load_trained(path)
        except Exception as exc:
            raise ExportError(str(exc)) from None
        kind = record["kind"]
        if kind in given and given[kind] != path:
            raise ExportError(f"{run} is an {kind} run and --{kind} {given[kind]} names another")
        given[kind] = path
        if approach is None:
            approach = {"m1": "A1", "m2": "A2"}.get(kind) if len(given) == 1 else None
    if approach is None:
        approach = "A3" if set(given) == {"m1", "m3"} else None
    if approach is None:
        raise ExportError("say which approach: --approach A1|A2|A3 with --m1/--m2/--m3 run folders")
    needed = ROLES[approach]
    missing = [r for r in needed if r not in given]
    extra = [r for r in given if r not in needed]
    if missing or extra:
        raise ExportError(f"{approach} needs run folders for {list(needed)}; missing {missing}, not used {extra}")
    return approach, {r: given[r] for r in needed}


def check_pose_source(m3_record: dict, m1_record: dict, runs: dict) -> None:
    """An M3 that learnt from one M1's estimates (train's pose_from) goes with that M1 and no other."""
    wanted = m3_record["provenance"].get("pose_from_sha256")
    if wanted is None:
        return
    have = m1_record.get("sha256")
    if have != wanted:
        got = f"{runs['m1']} (m1.onnx sha256 {have[:12]})" if have else f"the run {runs['m1']} (not exported yet)"
        raise ExportError(f"{runs['m3']} learnt from the estimates of the M1 in {m3_record['provenance'].get('pose_from')} "
                          f"(sha256 {wanted[:12]}), not {got}: export it with --m1 "
                          f"{m3_record['provenance'].get('pose_from')}")


def _quiet():
    """The dynamo exporter is chatty (torchvision absent, treespec deprecations); keep the export readable."""
    for name in ("torch.onnx", "torch._dynamo", "torch.export", "torch.fx"):
        logging.getLogger(name).setLevel(logging.ERROR)
    warnings.filterwarnings("ignore", module=r"torch\..*")
    warnings.filterwarnings("ignore", category=FutureWarning)


def export_onnx(model: torch.nn.Module, kind: str, path: str | Path) -> Path:
    """Write `model` (float32, eval) to ONNX with the role's input and output names and a dynamic batch."""
    import contextlib
    import io

    _quiet()
    model = model.float().eval()
    n = 2
    examples = {
        "image": torch.zeros((n, 60, 108, 3), dtype=torch.uint8),
        "odom": torch.zeros((n, 2), dtype=torch.float32),
        "pose": torch.zeros((n, 4), dtype=torch.float32),
    }
    names = list(INPUTS[kind])
    output = TARGET[kind]
    args = tuple(examples[k] for k in names)
    path = Path(path)
    sink = io.StringIO()
    try:
        with contextlib.redirect_stdout(sink), warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # "legacy TorchScript-based ONNX export"
            # The TorchScript exporter: about 1.5 s here against 5-20 s for the dynamo exporter, same graph
            # and parity; the dynamo exporter is the fallback.
            torch.onnx.export(
                model, args, str(path), input_names=names, output_names=[output],
                dynamic_axes={**{k: {0: "N"} for k in names}, output: {0: "N"}}, opset_version=OPSET, dynamo=False,
            )
    except Exception as first:
        try:
            batch = torch.export.Dim("N", min=1, max=65536)
            with contextlib.redirect_stdout(sink):
                torch.onnx.export(
                    model, args, str(path), input_names=names, output_names=[output],
                    dynamic_shapes=tuple({0: batch} for _ in names), opset_version=OPSET, external_data=False,
                    dynamo=True, verbose=False,
                )
        except Exception as exc:
            raise ExportError(f"{path}: ONNX export of {kind} failed: {first}; with dynamo: {exc}\n"
                              f"{sink.getvalue()[-2000:]}") from None
    flush_subnormals(path)
    return path


def flush_subnormals(path: str | Path) -> int:
    """Set the float32 weights too small for a normal float (|w| < 1.2e-38) to zero, in place; returns
    how many. Weight decay leaves a fifth of the convolution kernels' values subnormal, and every
    product with one costs the CPU a slow microcode path (how much: `follower bench subnormals`, BENCHMARKS.md).
    The outputs do not change (their contribution is below float32's resolution)."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    tiny = np.finfo(np.float32).tiny
    flushed = 0
    for tensor in model.graph.initializer:
        if tensor.data_type != onnx.TensorProto.FLOAT:
            continue
        a = numpy_helper.to_array(tensor)
        small = (a != 0) & (np.abs(a) < tiny)
        if small.any():
            flushed += int(small.sum())
            tensor.CopyFrom(numpy_helper.from_array(np.where(small, np.float32(0), a).astype(np.float32), tensor.name))
    if flushed:
        onnx.save(model, str(path))
    return flushed


def _session(path: Path):
    from follower.policy.onnx import session

    return session(path, threads=0)  # 0: ORT's default, every core (a one-off check, not the loop)


def _run(session, kind: str, arrays: dict[str, np.ndarray], batch: int = 256) -> np.ndarray:
    n = len(arrays[INPUTS[kind][0]])
    out = []
    for i in range(0, n, batch):
        feeds = {k: np.ascontiguousarray(arrays[k][i : i + batch]) for k in INPUTS[kind]}
        out.append(session.run([TARGET[kind]], feeds)[0])
    return np.concatenate(out)


def parity(model: torch.nn.Module, kind: str, onnx_path: Path, arrays: dict[str, torch.Tensor]) -> float:
    """Largest |ONNX Runtime - PyTorch| over `arrays` (float32, eval mode)."""
    model = model.float().eval()
    with torch.no_grad():
        ref = model(*(arrays[k] for k in INPUTS[kind])).numpy()
    got = _run(_session(onnx_path), kind, {k: v.numpy() for k, v in arrays.items()})
    if got.shape != ref.shape:
        raise ExportError(f"{onnx_path}: ONNX output shape {got.shape}, PyTorch {ref.shape}")
    return float(np.max(np.abs(got.astype(np.float64) - ref.astype(np.float64))))


def _sample_frames(ds: Dataset, n: int) -> dict[str, torch.Tensor]:
    """`n` real frames spread over the test sessions (or the whole file if it names none)."""
    sessions = ds.test_sessions() or ds.sessions
    index = []
    per = max(1, -(-n // len(sessions)))
    for s in sessions:
        length = ds.session_length(s)
        index.append((s, np.unique(np.linspace(0, length - 1, min(per, length)).astype(int))))
    arrays = load_arrays(ds, index, ("image", "pose", "odom", "control"))
    return {k: v[:n] for k, v in arrays.items()}


def _metrics(folder: Path, data: Path, approach: str, eval_max: int | None, split_name: str = "test") -> Metrics:
    """Test metrics of the policy in `folder`, loaded and run as the daemon runs it (follower
    experiments r2 does the same evaluation), with the spread over the sessions (users)."""
    from follower.learn.evaluation import evaluate, over_sessions

    ev = evaluate(data, [folder], split_name=split_name, max_frames=eval_max, progress=False)

    def rounded(values: dict) -> dict:
        return {k: round(v, 4) for k, v in values.items()}

    def over_users(by_session: dict, how) -> dict:
        return rounded(over_sessions(by_session, how))

    per_user = ev.per_session.get(approach, {})
    pose_per_user = ev.pose_per_session.get(approach, {})
    return Metrics(split="unseen users" if split_name == "all" else "test", frames=ev.frames,
                   r2=rounded(ev.r2[approach]), rmse=rounded(ev.rmse[approach]),
                   pose_r2=rounded(ev.pose_r2.get(approach, {})), baseline_r2=rounded(ev.r2["mean"]),
                   users=len(ev.sessions), r2_median=over_users(per_user, np.median), r2_worst=over_users(per_user, np.min),
                   pose_r2_worst=over_users(pose_per_user, np.min), data=str(data))


def _io_entry(kind: str, path: Path, parameters: int, optional: tuple[str, ...] = ()) -> ModelEntry:
    """The role's contract as the manifest declares it, with the `optional` outputs the file has (a view head)."""
    io = ROLE_IO[kind]
    outputs = {**io["outputs"], **{k: io["optional_outputs"][k] for k in optional}}
    return ModelEntry(
        file=path.name, sha256=sha256_file(path), parameters=parameters,
        inputs={k: TensorSpec(shape=list(shape), dtype=dtype) for k, (shape, dtype) in io["inputs"].items()},
        outputs={k: TensorSpec(shape=list(shape), dtype=dtype, fields=list(fields))
                 for k, (shape, dtype, fields) in outputs.items()},
    )


def _training_provenance(record: dict) -> TrainingProvenance:
    # lr: a run's config holds it (runs before 2026-12-21 did not copy it into their provenance)
    p = {"lr": record.get("config", {}).get("lr"), **record["provenance"]}
    keys = TrainingProvenance.model_fields
    return TrainingProvenance(**{k: v for k, v in p.items() if k in keys})


def _trained_files(record) -> dict[str, str]:
    """Each file a run trained on -> its sha256."""
    p = record["provenance"]
    return p.get("dataset_files") or ({p["dataset"]: p["dataset_sha256"]} if p.get("dataset") else {})


RANGE_PERCENTILES = (0.5, 99.5)  # of the true head distances trained on: the guard's interval


def trained_range(m1_record: dict, echo=print) -> RangeGuard | None:
    """The head distances an M1 was trained on (the manifest's [range_guard]): carried over from a
    policy folder, or measured on the run's training files where they are at hand (None otherwise)."""
    if m1_record.get("range_guard"):
        return RangeGuard(**m1_record["range_guard"])
    paths = [Path(f) for f in _trained_files(m1_record)]
    if not paths or not all(p.exists() for p in paths):
        echo("note: the files M1 trained on are not at hand: the policy gets no [range_guard]")
        return None
    distances = []
    for path in paths:
        with Dataset(path) as ds:
            distances += [np.hypot(*ds.read(s, "pose")[:, :2].T) for s in ds.sessions]
    lo, hi = np.percentile(np.concatenate(distances), RANGE_PERCENTILES)
    return RangeGuard(min_m=round(float(lo), 2), max_m=round(float(hi), 2),
                      source=f"p{RANGE_PERCENTILES[0]:g}-p{RANGE_PERCENTILES[1]:g} of the true distances in "
                             + " + ".join(map(str, paths)))


def export_policy(
    approach: str,
    runs: dict[str, str | Path],
    out: str | Path,
    *,
    name: str | None = None,
    description: str | None = None,
    data: str | Path | None = None,
    parity_frames: int = 64,
    metrics: bool = True,
    eval_max: int | None = None,
    test_data: str | Path | None = None,
    tolerance: float = TOLERANCE,
    mirror_average: bool = False,
    echo=print,
) -> Manifest:
    """Export the runs (role -> run folder) as policy folder `out`; returns the manifest read back."""
    if approach not in ROLES:
        raise ExportError(f"approach must be one of {sorted(ROLES)}, got {approach!r}")
    if set(runs) != set(ROLES[approach]):
        raise ExportError(f"{approach} needs run folders for {list(ROLES[approach])}, got {sorted(runs)}")
    out = Path(out)
    name = name or out.name
    trained = {}
    for role, run in runs.items():
        try:
            model, record = load_trained(run, role=role)
        except Exception as exc:
            raise ExportError(str(exc)) from None
        if record["kind"] != role:
            raise ExportError(f"{run} holds an {record['kind']} run, not {role}")
        trained[role] = (model, record)
    if "m3" in trained:
        check_pose_source(trained["m3"][1], trained["m1"][1], runs)
    datasets = [Path(f) for _, r in trained.values() for f in _trained_files(r)]  # the first: the first run's primary file
    if data is None and not datasets:
        raise ExportError("no dataset known for the parity check: give --data")
    data = Path(data) if data is not None else datasets[0]
    data_sha = sha256_file(data)
    for role, (_, record) in trained.items():
        if data_sha not in _trained_files(record).values():
            echo(f"note: {role} was trained on {record['provenance']['dataset']} "
                 f"(sha256 {record['provenance']['dataset_sha256'][:12]}), checking on {data} ({data_sha[:12]})")

    with staging(out) as tmp:
        with Dataset(data) as ds:
            frames = _sample_frames(ds, parity_frames)
            entries = {}
            for role, (model, record) in trained.items():
                path = tmp / f"{role}.onnx"
                if "source" in record:  # from a policy folder: the very file it flies, byte for byte
                    shutil.copyfile(record["source"], path)
                else:
                    export_onnx(model, role, path)
                diff = parity(model, role, path, frames)
                echo(f"{role}: ONNX Runtime vs PyTorch on {len(frames['image'])} real frames: max |diff| = {diff:.3g}")
                if not diff <= tolerance:
                    raise ExportError(f"{path.name}: ONNX Runtime differs from PyTorch by {diff:.3g} > {tolerance:g}")
                entries[role] = _io_entry(role, path, models.count_parameters(model), ("view",) if "view" in record else ())
            has_test = bool(ds.test_sessions())
        params = ControllerParams() if approach == "A1" else None
        now = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
        manifest = Manifest(
            name=name, approach=approach, description=description or DESCRIPTIONS[approach],
            input=InputSpec(width=108, height=60, color="rgb", resize=RESIZE, layout="NHWC", dtype="uint8",
                            scaling=models.INPUT_SCALING),
            models=entries, controller=params, mirror_average=mirror_average,
            view=trained["m1"][1].get("view") if "m1" in trained else None,
            range_guard=trained_range(trained["m1"][1], echo) if "m1" in trained else None,
            provenance=Provenance(dataset=str(data), dataset_sha256=data_sha, commit=git_commit(), date=now,
                                  training={r: _training_provenance(rec) for r, (_, rec) in trained.items()}),
        )
        write_manifest(manifest, tmp)
        if not metrics:
            result = None
        elif test_data is not None:  # a file of unseen users (the standard test set): every session
            result = _metrics(tmp, Path(test_data), approach, eval_max, split_name="all")
        else:
            result = _metrics(tmp, data, approach, eval_max) if has_test else None
        if result is not None:
            manifest = manifest.model_copy(update={"metrics": result})
            write_manifest(manifest, tmp)
        publish(manifest, tmp, out)
    if result is not None:
        echo("test R²: " + ", ".join(f"{k} {v:.3f}" for k, v in result.r2.items()))
    return load_manifest(out)


def remeasure(folder: str | Path, test_data: str | Path, *, echo=print) -> Manifest:
    """Measure the policy in `folder` anew on the unseen users of `test_data` and rewrite its [metrics]
    and model card (after the standard test set changed, or the way the policy runs: its manifest's
    `mirror_average`); its models are not touched. Returns the manifest read back."""
    folder = Path(folder)
    try:
        manifest = load_manifest(folder)
    except PolicyError as exc:
        raise ExportError(str(exc)) from None
    with staging(folder, source=folder) as tmp:
        metrics = _metrics(tmp, Path(test_data), manifest.approach, None, split_name="all")
        data = {**manifest.model_dump(mode="json", exclude_none=True), "metrics": metrics.model_dump(mode="json", exclude_none=True)}
        fresh = parse_manifest(data, str(tmp / "policy.toml"))  # validated afresh, not a copy of the loaded one
        write_manifest(fresh, tmp)
        publish(fresh, tmp, folder)
    echo(f"{folder}: " + ", ".join(f"{k} {x:.3f}" for k, x in metrics.r2.items()) + f" on {metrics.users} users of {test_data}")
    return load_manifest(folder)


@contextlib.contextmanager
def staging(out: Path, source: Path | None = None):
    """A fresh folder `<out>.partial` to build a policy in (a copy of the policy folder `source`, or
    empty); `publish` then moves it into place. If the build fails, the folder is removed."""
    tmp = partial_path(out)  # a folder here: written whole, then renamed by publish()
    shutil.rmtree(tmp, ignore_errors=True)
    if source is None:
        tmp.mkdir(parents=True)
    else:
        shutil.copytree(source, tmp)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def publish(manifest: Manifest, tmp: Path, out: Path) -> None:
    """Finish the policy folder `tmp` (its manifest written there): its model card, the check that it
    loads as the runtime loads it, then rename it to `out`, replacing an older one only once the new
    one is complete."""
    (tmp / "README.md").write_text(model_card(manifest))
    load_manifest(tmp)  # what the runtime will do
    if out.exists():
        old = out.with_name(out.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.rename(out)


def _fmt(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.3f}"


def model_card(m: Manifest) -> str:
    """The folder's README.md."""
    lines = [f"# Policy `{m.name}` ({m.approach})", "", m.description, ""]
    lines += ["## Models", "", "| role | file | parameters | inputs | outputs |", "|---|---|---|---|---|"]
    for role, e in m.models.items():
        def shape(v):
            return "(" + ", ".join(str(d) for d in v.shape) + ")"

        ins = ", ".join(f"`{k}` {v.dtype} {shape(v)}" for k, v in e.inputs.items())
        outs = ", ".join(f"`{k}` {v.dtype} {shape(v)} = {', '.join(v.fields or [])}" for k, v in e.outputs.items())
        lines.append(f"| {role} | `{e.file}` | {e.parameters:,} | {ins} | {outs} |")
    i = m.input
    lines += ["", "## Input", "",
              f"{i.width}x{i.height} {i.color.upper()} {i.dtype} {i.layout}, resized with `{i.resize}` "
              "(follower.video.preprocess). " + i.scaling + ".", ""]
    if m.mirror_average and "m1" in m.models:
        lines += ["## Mirror averaging", "",
                  "M1 runs on each frame and on the frame mirrored left-right, in one batch; the pose is the mean of "
                  "the two (the mirrored estimate's y and theta negated, theta averaged as a direction). Not the "
                  "paper's: one more M1 run a tick, for a pose that errs less on unseen people. The metrics below "
                  "include it.", ""]
    elif m.mirror_average:
        lines += ["## Mirror averaging", "",
                  "M2 runs on each frame with its odometry and on the frame mirrored left-right with vy negated, in "
                  "one batch; the control is the mean of the two (the mirrored control's ay and wz negated). Not the "
                  "paper's: one more M2 run a tick, for commands that err less on unseen people. The metrics below "
                  "include it.", ""]
    if m.range_guard is not None:
        g = m.range_guard
        lines += ["## Range guard", "",
                  f"M1 was trained on heads {g.min_m:g}-{g.max_m:g} m away ({g.source}). The approach acts on M1's "
                  "range only within that interval: an estimate beyond it is brought back to the nearest trained "
                  "distance, bearing kept (follower.core.guard), so a head read farther than any trained on is "
                  "approached from the farthest trained distance, never extrapolated. The metrics below include it.", ""]
    for section in (_card_view, _card_metrics, _card_quantization_and_provenance, _card_training):
        lines += section(m)
    return "\n".join(lines)


def _card_view(m: Manifest) -> list[str]:
    """The view head, if the M1 has one."""
    lines: list[str] = []
    if m.view is not None:
        v = m.view
        val = (f" On {v.val_users} held-out users ({v.val_frames} frames, {v.val_out_of_view:.1%} of them out of view) "
               f"it picks the right one of the three {v.val_accuracy:.1%} of the time and the right side for "
               f"{v.val_side_accuracy:.1%} of the heads out of view (the last clear sighting: {v.val_seen_side_accuracy:.1%}); "
               f"A1's ax and wz R² there are {v.val_r2['ax']:.3f} and {v.val_r2['wz']:.3f} with it, "
               f"{v.val_r2_without['ax']:.3f} and {v.val_r2_without['wz']:.3f} with controller C alone." if v.val_r2 else "")
        lines += ["## View head", "",
                  f"M1 has a second output, `view`: whether the head is in view or out of it (|bearing| > "
                  f"{v.bearing_limit_deg:g} degrees) to the left or right, from "
                  + (f"{v.hidden} hidden units" if v.hidden else "a logistic regression")
                  + f" on its {'pooled features' if v.features == 'pooled' else 'last feature map in three vertical bands'}, fitted on {v.train_frames} frames (and their mirrors) of {v.train_users} "
                  f"users of `{v.dataset}` (sha256 `{v.dataset_sha256[:12]}`), added to the M1 with sha256 "
                  f"`{v.source_sha256[:12]}` (its pose unchanged). By the probability that the head is out of view, A1 "
                  f"blends controller C's yaw rate with {v.turn_rate} rad/s towards the side where it was last seen "
                  f"clearly (in-view probability at least {v.seen_confidence:g}, |bearing| at least "
                  f"{v.seen_bearing_deg:g} degrees), and C's forward acceleration with {v.ax_scale:g} times itself "
                  "(follower.core.view; not the paper's)." + val, ""]
    return lines


def _card_metrics(m: Manifest) -> list[str]:
    """Controller C's parameters (A1) and the test metrics."""
    lines: list[str] = []
    if m.controller is not None:
        c = m.controller
        lines += ["## Controller C", "", ", ".join(f"{k} = {v}" for k, v in c.model_dump().items()), ""]
    if m.metrics is not None:
        mt = m.metrics
        where = (f"On {mt.users} unseen users (`{mt.data}`, {mt.frames} frames)" if mt.split == "unseen users"
                 else f"On the dataset's {mt.split} sessions ({mt.frames} frames)")
        lines += ["## Test metrics", "",
                  f"{where}, through ONNX Runtime, against the controller-C labels; median and worst R² over the "
                  "users. Paper: the authors' real test set, trained on 50k frames.", "",
                  "| variable | R² | median over users | worst user | RMSE | mean predictor R² | paper R² |",
                  "|---|---|---|---|---|---|---|"]
        for f in CONTROL_FIELDS:
            lines.append(f"| {f} | {_fmt(mt.r2.get(f))} | {_fmt(mt.r2_median.get(f))} | {_fmt(mt.r2_worst.get(f))} | "
                         f"{_fmt(mt.rmse.get(f))} | {_fmt(mt.baseline_r2.get(f))} | {_fmt(PAPER_R2.get(f))} |")
        if mt.pose_r2:
            lines += ["", "M1 pose estimate R² (theta wrap-aware): " + ", ".join(f"{k} {_fmt(v)}" for k, v in mt.pose_r2.items())]
            if mt.pose_r2_worst:
                lines += ["", "worst user: " + ", ".join(f"{k} {_fmt(v)}" for k, v in mt.pose_r2_worst.items())]
        lines.append("")
    return lines


def _card_quantization_and_provenance(m: Manifest) -> list[str]:
    """How an int8 policy was made, and where the policy came from."""
    lines: list[str] = []
    if m.quantization is not None:  # an int8 policy (follower.learn.quantize)
        q, c = m.quantization, m.quantization.calibration
        lines += ["## Quantization", "",
                  f"int8 ({q.format}: weights {q.weights}, activations {q.activations}) for "
                  f"{', '.join(sorted(q.source_sha256))}, made {q.date} from `{q.source}`; activation ranges "
                  f"({c.method}{f' {c.percentile}' if c.percentile else ''}) from {c.frames} frames of the "
                  f"{c.sessions} training sessions of `{c.dataset}` (sha256 `{c.dataset_sha256}`)"
                  + (f"; on {c.check_frames} other training frames its RMS difference to fp32 is {c.rms_difference} of "
                     "the outputs' spread" if c.rms_difference is not None else "")
                  + ". Measure its R² with `follower experiments r2`.", ""]
    if m.provenance is not None:
        p = m.provenance
        lines += ["## Provenance", "", f"- dataset: `{p.dataset}` (sha256 `{p.dataset_sha256}`)",
                  f"- exported {p.date} at commit `{p.commit}`"]
        for role, t in p.training.items():
            several = t.dataset_files is not None and len(t.dataset_files) > 1
            lines.append(
                f"- {role}: seed {t.seed}, {t.train_size} training frames"
                + (" of " + " + ".join(f"`{f}`" for f in t.dataset_files) if several else "") + f", {t.epochs} epochs "
                f"(best {t.best_epoch}, restored; stopped by {t.stop_reason}), {t.training_seconds:.0f} s of training "
                f"({t.precision}), commit `{t.commit}`, {t.date}")
        lines.append("")
    return lines


def _card_training(m: Manifest) -> list[str]:
    """How the models were trained: the paper's recipe and what differs from it."""
    lines: list[str] = []
    training = m.provenance.training.values() if m.provenance is not None else []
    extra = ""
    if any(t.augment == "photometric" for t in training):
        extra += " Photometric augmentation (exposure, contrast, white balance, gamma, saturation, noise; not the paper's)."
    if any(t.val_mode == "sessions" for t in training):
        extra += " Validation and early stopping on held-out users (val_mode sessions), not on random frames."
    if any(t.pose_head == "polar" for t in training):
        extra += (" M1 learnt range, bearing, z and theta (polar pose head, wrap-aware theta loss; not the paper's);"
                  " the graph turns them into x, y, z, theta.")
    if any(t.control_loss for t in training):
        extra += (" M1's loss added controller C's error on its pose against the control labels, weighted "
                  + ", ".join(f"{t.control_loss:g} ({t.control_error or 'abs'})" for t in training if t.control_loss)
                  + " (not the paper's): M1 learnt the pose that makes A1's commands right.")
    if any(t.pose_from for t in training):
        extra += (" M3 learnt from the estimates of the M1 in " + ", ".join(f"`{t.pose_from}`" for t in training if t.pose_from)
                  + " on users that M1 never saw, not from the true poses (not the paper's): what A3 feeds it in flight.")
    if any(t.init for t in training):
        extra += " Warm start: " + ", ".join(
            f"{r} from `{t.init}`" + (f" (sha256 `{t.init_sha256[:12]}`)" if t.init_sha256 else "")
            for r, t in m.provenance.training.items() if t.init) + "."
    rates = {r: t.lr for r, t in m.provenance.training.items() if t.lr is not None and t.lr != 1e-3} if m.provenance else {}
    if rates:
        extra += " Initial learning rate " + ", ".join(f"{r} {v:g}" for r, v in rates.items()) + " instead of 1e-3."
    lines += ["## Training", "",
              "Summed per-output MAE, Adam 1e-3, batch 64, LR x0.316 after 5 epochs without improvement, early "
              "stopping after 10, at most 200 epochs, horizontal flip p=0.5 (negating y, theta, vy, ay, wz), L2 1e-4 "
              "on convolution kernels; the best validation epoch is restored." + extra + " See docs/learning.md.", ""]
    return lines
