"""Training M1, M2, M3 with the paper's procedure, fast on a small CPU, resumable.

Procedure (Mantegazza et al. 2019, and the authors' script):
- loss: the sum over the 4 outputs of each output's mean absolute error (SI units, unweighted);
- Adam, learning rate 1e-3, batch 64; reduce the learning rate x0.316 after 5 epochs without a better
  validation loss; stop after 10; at most 200 epochs;
- L2 1e-4 (Keras `l2(1e-4)`, i.e. 1e-4 * sum w^2) on convolution kernels only, applied as Adam weight decay
  2e-4 on those tensors (the same gradient); no dropout;
- horizontal flip with p = 0.5, which negates exactly y, theta (pose), vy (odometry), ay, wz (control);
- optionally (`augment = "photometric"`, not the paper's) random exposure, contrast, white balance, gamma,
  saturation and noise per image;
- M3 learns from the TRUE poses (at test time A3 feeds it M1's predictions), or optionally (`pose_from`,
  not the paper's) from a given M1's estimates on the data's images, i.e. what A3 will really feed it;
- optionally (`pose_head = "polar"`, not the paper's) M1 predicts range, bearing, z and theta, and its loss
  is |range error| + range * |bearing error| + |z error| + |theta error wrapped to [-pi, pi)|: the
  lateral error in metres without the range's share, and no 2 pi penalty for a head seen from behind;
- optionally (`control_loss` w > 0, M1 only, not the paper's) the loss adds w times the error of
  controller C fed with M1's pose against the control labels (`control_error`: the summed absolute
  errors, or "r2" the squared errors over each command's variance, i.e. the sum of 1 - R²): M1 learns
  the pose that makes A1's commands right, for instance a heading it cannot see well pulled towards
  what costs the least;
- optionally (`init`) the weights start from another run's best ones (a warm start, recorded);
- unlike the authors' script, which kept the last epoch's weights, the best validation epoch is restored.

Speed: images stay in memory as uint8 NHWC and are converted per batch inside the model; the permuted
NCHW view is channels-last, and the model runs under bfloat16 autocast (this CPU has AMX-BF16), about 2x
faster than float32 (bench/train_speed.py; docs/learning.md).

Outputs in the run folder: checkpoint.pt (resume state, written atomically after every epoch; running the
same command again resumes), model.pt (best weights + config + provenance, what export reads), run.json,
history.json, train.log.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import hashlib
import math
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from follower.core.jsonable import to_json
from follower.files import replacing, sha256_file, write_text_atomic
from follower.core.mirror import FLIPPED_COLUMNS
from follower.learn import models
from follower.learn.control_loss import ERRORS as CONTROL_ERRORS
from follower.learn.control_loss import ControlLoss, make_control_loss
from follower.dataset import (FIELDS, CombinedDataset, Dataset, DatasetError, Index,
                                    held_out, split)

# What bench/train_speed.py measured fastest without a loss penalty (docs/learning.md).
PRECISION = "bf16"
CHANNELS_LAST = True

# Columns negated by the horizontal flip: pose (y, theta), odom (vy), control (ay, wz).
FLIP_COLUMNS = FLIPPED_COLUMNS

# Which arrays each model reads and what it predicts.
INPUTS = {"m1": ("image",), "m2": ("image", "odom"), "m3": ("pose", "odom")}
TARGET = {"m1": "pose", "m2": "control", "m3": "control"}

AUGMENTS = ("none", "photometric")
CHECKPOINT = "checkpoint.pt"
MODEL_FILE = "model.pt"


class TrainError(Exception):
    """A run that cannot start or continue; the message says why."""


@dataclass
class TrainConfig:
    model: str
    data: str | list[str]  # a dataset file, or several (CombinedDataset: the first one's split)
    out: str
    size: int | None = None  # training frames drawn at random (seeded); None = the whole training split
    seed: int = 0
    val_mode: str = "frames"
    val_frames: int = 13_000
    val_sessions: int = 2  # val_mode "sessions": whole users held out
    split_seed: int = 0  # fixed, so every replica of a sweep sees the same validation set
    time_budget_min: float | None = None
    epochs_max: int = 200
    batch_size: int = 64
    lr: float = 1e-3
    lr_factor: float = 0.316
    lr_patience: int = 5
    stop_patience: int = 10
    l2: float = 1e-4
    flip_p: float = 0.5
    augment: str = "none"  # "photometric": see `photometric` (a deviation from the paper, off in its recipe)
    pose_head: str = "cartesian"  # M1's output encoding, models.POSE_HEADS ("polar": not the paper's)
    control_loss: float = 0.0  # M1: weight of controller C's error on its pose in the loss (not the paper's)
    control_error: str = "abs"  # that error: control_loss.ERRORS ("abs" summed, "r2" squared over variance)
    init: str | None = None  # a run or policy folder whose best weights this run starts from
    # M3 only: a policy folder with an M1 whose estimates, on this data's images, replace the true pose
    # as M3's input (not the paper's: M3 then learns the control from what A3 will really see)
    pose_from: str | None = None
    precision: str = "auto"  # "auto": PRECISION for the image models, fp32 for M3 (tiny; speed moot)
    channels_last: bool = CHANNELS_LAST
    threads: int | None = 2
    eval_batch: int = 256

    def __post_init__(self):
        if not isinstance(self.data, str):
            self.data = [str(d) for d in self.data]
            if not self.data:
                raise TrainError("no dataset file given")
            if len(self.data) == 1:  # the same run as the file given alone
                self.data = self.data[0]
        if self.augment not in AUGMENTS:
            raise TrainError(f"augment must be one of {AUGMENTS}, got {self.augment!r}")
        if self.pose_head not in models.POSE_HEADS:
            raise TrainError(f"pose_head must be one of {models.POSE_HEADS}, got {self.pose_head!r}")
        if self.pose_head != "cartesian" and self.model != "m1":
            raise TrainError(f"pose_head {self.pose_head!r} applies to m1 only")
        if not (math.isfinite(self.control_loss) and self.control_loss >= 0):
            raise TrainError(f"control_loss must be a finite weight >= 0, got {self.control_loss}")
        if self.control_error not in CONTROL_ERRORS:
            raise TrainError(f"control_error must be one of {CONTROL_ERRORS}, got {self.control_error!r}")
        if self.control_error != "abs" and not self.control_loss:
            raise TrainError(f"control_error {self.control_error!r} needs a control_loss weight above 0")
        if self.control_loss and self.model != "m1":
            raise TrainError("control_loss applies to m1 only")
        if self.pose_from is not None and self.model != "m3":
            raise TrainError("pose_from applies to m3 only")
        if self.precision == "auto":
            self.precision = "fp32" if self.model == "m3" else PRECISION

    # Keys that may change between a run and its resumption.
    RESUMABLE_CHANGES = ("out", "time_budget_min", "epochs_max", "threads", "eval_batch")

    def identity(self) -> dict:
        d = dataclasses.asdict(self)
        for k in self.RESUMABLE_CHANGES:
            d.pop(k)
        d["data"] = [str(Path(f).resolve()) for f in self.data] if isinstance(self.data, list) else str(Path(self.data).resolve())
        return d

    @property
    def data_files(self) -> list[str]:
        return self.data if isinstance(self.data, list) else [self.data]


# --- pieces (tested on their own) -------------------------------------------------------------------


def summed_mae(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Sum over outputs of each output's mean absolute error."""
    return (pred.float() - target.float()).abs().mean(dim=0).sum()


def polar_pose_errors(raw: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Per-sample errors (N, 4) of a polar M1's raw outputs (range, bearing, z, theta) against true poses
    (x, y, z, theta): |range|, range * |bearing| (about the lateral error, m), |z|, |theta| (wrapped)."""
    truth = models.to_polar(pose.float())
    raw = raw.float()
    return torch.stack([
        (raw[:, 0] - truth[:, 0]).abs(),
        truth[:, 0] * models.wrap(raw[:, 1] - truth[:, 1]).abs(),
        (raw[:, 2] - truth[:, 2]).abs(),
        models.wrap(raw[:, 3] - truth[:, 3]).abs(),
    ], dim=1)


def sample_losses(model: torch.nn.Module, kind: str, batch: dict[str, torch.Tensor],
                  control: ControlLoss | None = None) -> torch.Tensor:
    """Per-sample loss (N,): the sum over outputs of the absolute errors the model is trained on (the
    paper's summed MAE is their batch mean), plus, for M1, `control` of controller C fed with its pose
    (the batch then needs "odom" and "control")."""
    target = batch[TARGET[kind]].float()
    if getattr(model, "pose_head", "cartesian") == "polar":
        raw = model.raw(batch["image"])
        loss = polar_pose_errors(raw, target).sum(dim=1)
        prediction = models.from_polar(raw) if control is not None else None
    else:
        prediction = forward(model, kind, batch).float()
        loss = (prediction - target).abs().sum(dim=1)
    if control is not None:  # M1 only (TrainConfig): the prediction is a pose
        loss = loss + control(prediction, batch["odom"], batch["control"])
    return loss


def autocast(precision: str):
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    if precision == "fp32":
        return contextlib.nullcontext()
    raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")


def flip(batch: dict[str, torch.Tensor], mask: torch.Tensor) -> dict[str, torch.Tensor]:
    """Mirror the rows of `batch` where `mask` is true: images left-right, and negate y, theta, vy, ay, wz.

    `batch` maps array names (image (N, H, W, 3), pose, odom, control) to tensors; returns new tensors.
    """
    out = {}
    for key, value in batch.items():
        value = value.clone()
        if key == "image":
            value[mask] = value[mask].flip(2)
        elif key in FLIP_COLUMNS:
            cols = list(FLIP_COLUMNS[key])
            sign = torch.ones(value.shape[-1], dtype=value.dtype)
            sign[cols] = -1
            value[mask] = value[mask] * sign
        out[key] = value
    return out


def photometric(image: torch.Tensor, rng: np.random.Generator, p: float = 0.8) -> torch.Tensor:
    """Random exposure, contrast, white balance, gamma, saturation and sensor noise per image.

    `image` is a uint8 (N, H, W, 3) batch; returns a new one. Each image is changed with probability p,
    within what a camera's auto-exposure and white balance and a room's light do to a face (labels
    are unchanged: nothing moves). The draws come from `rng`, so a resumed run repeats them.
    """
    n = len(image)
    on = rng.random(n) < p
    gain = np.exp(rng.uniform(np.log(0.6), np.log(1.5), n))
    contrast = rng.uniform(0.7, 1.3, n)
    balance = rng.uniform(0.85, 1.15, (n, 3))
    gamma = np.exp(rng.uniform(np.log(0.8), np.log(1.25), n))
    saturation = rng.uniform(0.6, 1.4, n)
    noise = rng.uniform(0.0, 8.0, n) * (rng.random(n) < 0.5)
    seed = int(rng.integers(2**31))
    for name, v in (("gain", gain), ("contrast", contrast), ("gamma", gamma), ("saturation", saturation), ("noise", noise)):
        v[~on] = 0.0 if name == "noise" else 1.0
    balance[~on] = 1.0

    def col(v):  # (N,) or (N, 3) -> broadcastable over (N, H, W, 3)
        t = torch.as_tensor(v, dtype=torch.float32)
        return t.view(n, 1, 1, -1)

    x = image.float() / 255.0
    x = x * col(gain) * col(balance)
    grey = x.mean(dim=3, keepdim=True)
    x = grey + (x - grey) * col(saturation)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = mean + (x - mean) * col(contrast)
    x = x.clamp(0.0, 1.0) ** col(gamma)
    out = x * 255.0
    if noise.any():
        g = torch.Generator().manual_seed(seed)
        out = out + torch.randn(out.shape, generator=g) * col(noise)
    out = out.round().clamp(0, 255).to(torch.uint8)
    out[torch.from_numpy(~on)] = image[torch.from_numpy(~on)]
    return out


def load_many(ds: Dataset | CombinedDataset, indexes: list[Index], keys: tuple[str, ...]) -> list[dict[str, torch.Tensor]]:
    """For each index, the rows of the arrays `keys` concatenated over sessions, as tensors (images stay
    uint8, the rest float32). Each session is read once, whole (h5py's row selection costs ~7 ms a row
    on these files; a whole 5k-frame session 0.4 s), unless only a handful of its rows are wanted.
    The outputs are allocated up front and filled, so the peak memory is theirs plus one session's."""
    wanted: dict[str, list[tuple[int, np.ndarray]]] = {}
    for i, index in enumerate(indexes):
        for session, rows in index:
            if len(rows):
                wanted.setdefault(session, []).append((i, np.asarray(rows)))
    sizes = [sum(len(r) for _, r in index) for index in indexes]
    out = [{k: np.empty((n, *FIELDS[k][0]), np.uint8 if k == "image" else np.float32) for k in keys} for n in sizes]
    filled = [0] * len(indexes)
    for session, selections in wanted.items():
        total = sum(len(r) for _, r in selections)
        for k in keys:
            whole = ds.read(session, k) if total > 32 else None
            at = list(filled)
            for i, rows in selections:
                if whole is None:
                    order = np.argsort(rows)
                    a = ds.read(session, k, rows[order])  # h5py wants increasing indices
                    a = a[np.argsort(order)]
                else:
                    a = whole[rows]
                out[i][k][at[i] : at[i] + len(rows)] = a
                at[i] += len(rows)
        for i, rows in selections:
            filled[i] += len(rows)
    if not all(sizes):  # after the reads, so that a bad session is named first
        raise DatasetError(f"{ds.path}: the selection is empty")
    return [{k: torch.from_numpy(a) for k, a in d.items()} for d in out]


def estimated_poses(policy: str | Path, arrays: list[dict[str, torch.Tensor]], log) -> dict:
    """Replace each dict's "pose" by the M1 of `policy` (a policy folder) on its "image", through ONNX
    Runtime as the daemon runs it, and drop the images; returns the M1 file and its sha256."""
    from follower.learn.from_onnx import onnx_pose_predictions
    from follower.policy.base import PolicyError
    from follower.policy.manifest import load_manifest

    try:
        manifest = load_manifest(policy)
    except PolicyError as exc:
        raise TrainError(f"pose_from: {exc}") from None
    if "m1" not in manifest.models:
        raise TrainError(f"pose_from: {policy} ({manifest.approach}) has no M1")
    path = Path(policy) / manifest.models["m1"].file
    t0 = time.perf_counter()
    for a in arrays:
        a["pose"] = torch.from_numpy(onnx_pose_predictions(path, a.pop("image").numpy(),
                                                           mirror_average=manifest.mirror_average))
    log(f"pose input: M1 of {policy} ({manifest.models['m1'].sha256[:12]}"
        f"{', mirror-averaged' if manifest.mirror_average else ''}) on {sum(len(a['pose']) for a in arrays)} "
        f"frames in {time.perf_counter() - t0:.0f} s")
    return {"source": str(path), "sha256": manifest.models["m1"].sha256}


def load_arrays(ds: Dataset, index: Index, keys: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """The rows `index` of the arrays `keys`, concatenated over sessions, as tensors (images stay uint8)."""
    return load_many(ds, [index], keys)[0]


def subsample(index: Index, size: int | None, seed: int) -> Index:
    """`size` frames drawn at random without replacement from `index` (seeded); all of them if None."""
    total = sum(len(r) for _, r in index)
    if size is None or size >= total:
        if size is not None and size > total:
            raise TrainError(f"--size {size} exceeds the {total} training frames available")
        return index
    if size <= 0:
        raise TrainError(f"--size must be positive, got {size}")
    chosen = np.zeros(total, bool)
    chosen[np.random.default_rng([seed, 1]).choice(total, size=size, replace=False)] = True
    out, start = [], 0
    for s, rows in index:
        mask = chosen[start : start + len(rows)]
        out.append((s, np.asarray(rows)[mask]))
        start += len(rows)
    return [(s, r) for s, r in out if len(r)]


def forward(model: torch.nn.Module, kind: str, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    return model(*(batch[k] for k in INPUTS[kind]))


def evaluate(model, kind: str, arrays: dict[str, torch.Tensor], precision: str, batch_size: int = 256,
             control: ControlLoss | None = None) -> float:
    """The training loss over `arrays` (eval mode, no augmentation): summed MAE, and C's error if weighted."""
    model.eval()
    n = len(arrays[TARGET[kind]])
    total = 0.0
    with torch.no_grad(), autocast(precision):
        for i in range(0, n, batch_size):
            b = {k: v[i : i + batch_size] for k, v in arrays.items()}
            total += float(sample_losses(model, kind, b, control).sum())
    return total / n


def predict(model, kind: str, arrays: dict[str, torch.Tensor], precision: str = "fp32", batch_size: int = 256) -> np.ndarray:
    model.eval()
    n = len(arrays[INPUTS[kind][0]])
    outs = []
    with torch.no_grad(), autocast(precision):
        for i in range(0, n, batch_size):
            b = {k: v[i : i + batch_size] for k, v in arrays.items()}
            outs.append(forward(model, kind, b).float().numpy())
    return np.concatenate(outs)


def open_data(data: str | list[str]) -> Dataset | CombinedDataset:
    """The training data: one file, or several read as one (follower.dataset.CombinedDataset)."""
    return Dataset(data) if isinstance(data, str) else CombinedDataset(data)


def data_digests(files: list[str]) -> tuple[str, dict[str, str]]:
    """The data's sha256 (a file's own; for several files, the sha256 of theirs, one a line, in order)
    and each file's."""
    each = {f: sha256_file(f) for f in files}
    if len(files) == 1:
        return each[files[0]], each
    return hashlib.sha256("\n".join(each.values()).encode()).hexdigest(), each


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=10
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def _save_atomic(obj, path: Path) -> None:
    with replacing(path) as partial:
        torch.save(obj, partial)


def _write_json(obj, path: Path) -> None:
    write_text_atomic(path, to_json(obj, indent=2) + "\n")  # strict: a NaN loss is null


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Adam:
    conv = {id(p) for p in models.conv_weights(model)}
    decayed = [p for p in model.parameters() if id(p) in conv]
    rest = [p for p in model.parameters() if id(p) not in conv]
    groups = [{"params": rest, "weight_decay": 0.0}]
    if decayed:
        # Keras l2(c) adds c * sum(w^2) to the loss: gradient 2c*w, which is Adam's weight_decay = 2c.
        groups.append({"params": decayed, "weight_decay": 2.0 * cfg.l2})
    return torch.optim.Adam(groups, lr=cfg.lr)


# --- the run ----------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    out: Path
    epochs: int
    best_epoch: int
    best_val: float
    stop_reason: str
    train_seconds: float
    history: list


class _Log:
    def __init__(self, path: Path, echo):
        self.path = path
        self.echo = echo

    def __call__(self, msg: str) -> None:
        line = f"{_now()} {msg}"
        with open(self.path, "a") as f:
            f.write(line + "\n")
        if self.echo:
            self.echo(msg)


@dataclass
class TrainState:
    """A run's progress: checkpoint.pt holds it (as a dict of these fields) after every epoch, so that
    a stopped run resumes where it was. Older checkpoints may lack the fields that came later."""

    identity: dict  # TrainConfig.identity(): a resumed run must be the same run
    config: dict
    dataset_sha256: str
    dataset_files: dict | None = None  # file -> sha256
    pose_from_sha256: str | None = None
    init_sha256: str | None = None
    started: str = ""
    epoch: int = 0  # epochs completed
    best_val: float = math.inf
    best_epoch: int = 0
    since_best: int = 0
    best_state: dict | None = None  # the best epoch's weights
    history: list = dataclasses.field(default_factory=list)  # one dict per epoch
    train_seconds: float = 0.0
    stopped_early: bool = False
    # What the next epoch continues from (None before the first one ends).
    model: dict | None = None
    optimizer: dict | None = None
    scheduler: dict | None = None
    numpy_rng: dict | None = None
    torch_rng: torch.Tensor | None = None

    def to_checkpoint(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}  # no deep copy of the weights

    @classmethod
    def from_checkpoint(cls, data: dict) -> "TrainState":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


def train(cfg: TrainConfig, *, progress: bool = True, echo=print) -> TrainResult:
    """Train (or resume) the run in `cfg.out`; returns when it stops. See the module docstring."""
    kind = cfg.model
    if kind not in models.MODELS:
        raise TrainError(f"unknown model {kind!r}: expected m1, m2 or m3")
    if cfg.precision not in ("fp32", "bf16"):
        raise TrainError(f"precision must be fp32 or bf16, got {cfg.precision!r}")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    log = _Log(out / "train.log", echo)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)

    ckpt_path = out / CHECKPOINT
    state = _read_checkpoint(cfg, ckpt_path)
    train_arrays, val_arrays, load_s = _load_run_data(cfg)
    pose_source = None
    if cfg.pose_from:
        pose_source = estimated_poses(cfg.pose_from, [train_arrays, val_arrays], log)
    n_train, n_val = len(train_arrays[TARGET[kind]]), len(val_arrays[TARGET[kind]])
    control = make_control_loss(cfg.control_loss, cfg.control_error, train_arrays["control"]) if cfg.control_loss else None

    model, init_sha256 = _build_model(cfg, train_arrays, fresh=state is None)
    opt = make_optimizer(model, cfg)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=cfg.lr_factor, patience=cfg.lr_patience)

    if state is None:
        rng = np.random.default_rng([cfg.seed, 2])
        digest, files = data_digests(cfg.data_files)
        state = TrainState(identity=cfg.identity(), config=dataclasses.asdict(cfg), dataset_sha256=digest,
                           dataset_files=files, pose_from_sha256=pose_source["sha256"] if pose_source else None,
                           init_sha256=init_sha256, started=_now())
        log(f"start {kind}: {n_train} training frames, {n_val} validation ({cfg.val_mode}), data {' + '.join(cfg.data_files)}, "
            f"seed {cfg.seed}, {cfg.precision}{' channels-last' if cfg.channels_last else ''}, loaded in {load_s:.1f} s"
            + (f", pose head {cfg.pose_head}" if kind == "m1" else "")
            + (f", control loss x{cfg.control_loss:g} ({cfg.control_error})" if cfg.control_loss else "") + (f", weights from {cfg.init}" if cfg.init else ""))
    else:
        rng = _resume(cfg, state, pose_source, model, opt, sched)
        log(f"resume {kind} after epoch {state.epoch} (best {state.best_val:.4f} at epoch {state.best_epoch}, "
            f"{state.train_seconds:.0f} s trained)")

    budget_s = cfg.time_budget_min * 60.0 if cfg.time_budget_min is not None else None
    last_epoch_s = state.history[-1]["seconds"] if state.history else 0.0
    stop_reason = "early_stopping" if state.stopped_early else None

    while stop_reason is None:
        if state.epoch >= cfg.epochs_max:
            stop_reason = "epochs_max"
            break
        if budget_s is not None and state.train_seconds + last_epoch_s > budget_s:
            stop_reason = "time_budget"
            break
        epoch = state.epoch + 1
        e0 = time.perf_counter()
        lr = opt.param_groups[0]["lr"]
        train_loss, ips = _epoch(cfg, model, opt, train_arrays, control, rng, state, progress)
        val_loss = evaluate(model, kind, val_arrays, cfg.precision, cfg.eval_batch, control)
        sched.step(val_loss)
        seconds = time.perf_counter() - e0
        improved = val_loss < state.best_val
        if improved:
            state.best_val, state.best_epoch, state.since_best = val_loss, epoch, 0
            state.best_state = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
        else:
            state.since_best += 1
        state.history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss, "lr": lr,
                              "images_per_s": ips, "seconds": seconds})
        state.epoch = epoch
        state.train_seconds += seconds
        last_epoch_s = seconds
        if state.since_best >= cfg.stop_patience:
            state.stopped_early = True
            stop_reason = "early_stopping"
        state.model, state.optimizer, state.scheduler = model.state_dict(), opt.state_dict(), sched.state_dict()
        state.numpy_rng, state.torch_rng = rng.bit_generator.state, torch.get_rng_state()
        _save_atomic(state.to_checkpoint(), ckpt_path)
        _write_json(state.history, out / "history.json")
        log(f"epoch {epoch:3d}  train {train_loss:.4f}  val {val_loss:.4f}{' *' if improved else '  '}  lr {lr:.2e}  "
            f"{ips:.0f} images/s  {seconds:.1f} s")

    if state.best_state is None:
        raise TrainError(f"{out}: no epoch completed (time budget too small?)")
    return _finish(cfg, state, stop_reason, n_train, n_val, log)


def _read_checkpoint(cfg: TrainConfig, ckpt_path: Path) -> TrainState | None:
    """The run's state to resume, None to start; a TrainError if the folder holds another run."""
    if not ckpt_path.exists():
        return None
    try:
        data = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    except Exception as exc:  # a torn or foreign file
        raise TrainError(f"{ckpt_path}: cannot read the checkpoint ({exc}); remove it to start over") from None
    # A key added to the config since the checkpoint was written had its default then.
    defaults = TrainConfig(model=cfg.model, data=cfg.data, out=cfg.out).identity()
    stored = {**{k: v for k, v in defaults.items() if k not in data["identity"]}, **data["identity"]}
    if stored != cfg.identity():
        diff = {k: (stored.get(k), v) for k, v in cfg.identity().items() if stored.get(k) != v}
        raise TrainError(f"{Path(cfg.out)} holds a different run (checkpoint vs now: {diff}); use another --out")
    return TrainState.from_checkpoint(data)


def _load_run_data(cfg: TrainConfig):
    """(training arrays, validation arrays, seconds to load): the paper's split, then the training
    subsample; everything in memory."""
    kind = cfg.model
    with open_data(cfg.data) as ds:
        if held_out(ds.attrs):
            raise TrainError(f"{cfg.data} is {held_out(ds.attrs)}: never train on it")
        sp = split(ds, val_frames=cfg.val_frames, val_mode=cfg.val_mode, val_sessions=cfg.val_sessions,
                   seed=cfg.split_seed)
        train_index = subsample(sp.train, cfg.size, cfg.seed)
        keys = (tuple(INPUTS[kind]) + (TARGET[kind],) + (("image",) if cfg.pose_from else ())
                + (("odom", "control") if cfg.control_loss else ()))
        keys = tuple(dict.fromkeys(keys))
        t0 = time.perf_counter()
        train_arrays, val_arrays = load_many(ds, [train_index, sp.val], keys)
        return train_arrays, val_arrays, time.perf_counter() - t0


def _build_model(cfg: TrainConfig, train_arrays: dict, *, fresh: bool):
    """(model, sha256 of the warm start's ONNX file or None). A fresh run seeds the initial weights
    and takes --init's; a resumed one gets its weights from the checkpoint."""
    kind = cfg.model
    if fresh:
        torch.manual_seed(cfg.seed)  # the initial weights follow the seed
    model = models.build(kind, cfg.pose_head)
    init_sha256 = None  # of the policy's ONNX file, when the warm start is a policy folder (it may be replaced)
    if fresh and cfg.init:
        warm, record = load_trained(cfg.init, role=kind)
        init_sha256 = record.get("sha256")
        if record["kind"] != kind:
            raise TrainError(f"--init {cfg.init} holds {record['kind']}, not {kind}")
        if getattr(warm, "folded_batchnorms", None):  # weights read back from a policy's ONNX file
            from follower.learn.from_onnx import unfold_batchnorms

            sample = train_arrays["image"][:256]
            unfold_batchnorms(warm, *([sample] if kind == "m1" else [sample, train_arrays["odom"][:256]]))
        model.load_state_dict(warm.state_dict())
    if cfg.channels_last and kind != "m3":
        model = model.to(memory_format=torch.channels_last)
    return model, init_sha256


def _resume(cfg: TrainConfig, state: TrainState, pose_source, model, opt, sched) -> np.random.Generator:
    """Restore the weights, optimiser, scheduler and random states; the data and the M1 the poses come
    from must be those the run started with. Returns the run's numpy generator."""
    out = Path(cfg.out)
    digest, _ = data_digests(cfg.data_files)
    if digest != state.dataset_sha256:
        raise TrainError(f"{' + '.join(cfg.data_files)} changed since the run in {out} started (sha256 {digest[:12]}, was "
                         f"{state.dataset_sha256[:12]}); use another --out")
    if pose_source and state.pose_from_sha256 != pose_source["sha256"]:
        raise TrainError(f"{cfg.pose_from}'s M1 changed since the run in {out} started (sha256 "
                         f"{pose_source['sha256'][:12]}); use another --out")
    model.load_state_dict(state.model)
    opt.load_state_dict(state.optimizer)
    sched.load_state_dict(state.scheduler)
    rng = np.random.default_rng()
    rng.bit_generator.state = state.numpy_rng
    torch.set_rng_state(state.torch_rng)
    return rng


def _epoch(cfg: TrainConfig, model, opt, train_arrays: dict, control, rng, state: TrainState, progress: bool):
    """One pass over the training frames in a random order, flipped and augmented; returns (mean
    training loss, images per second of the steps)."""
    from tqdm import tqdm

    kind = cfg.model
    n_train = len(train_arrays[TARGET[kind]])
    model.train()
    perm = torch.from_numpy(rng.permutation(n_train))
    steps = math.ceil(n_train / cfg.batch_size)
    lr = opt.param_groups[0]["lr"]
    prev_val = state.history[-1]["val_loss"] if state.history else float("nan")
    bar = tqdm(total=steps, desc=f"{kind} epoch {state.epoch + 1}", unit="batch", disable=not progress, leave=False,
               dynamic_ncols=True)
    loss_sum, seen, step_time = 0.0, 0, 0.0
    for b in range(steps):
        idx = perm[b * cfg.batch_size : (b + 1) * cfg.batch_size]
        s0 = time.perf_counter()
        batch = {k: v[idx] for k, v in train_arrays.items()}
        mask = torch.from_numpy(rng.random(len(idx)) < cfg.flip_p)
        batch = flip(batch, mask)
        if cfg.augment == "photometric" and "image" in batch:
            batch["image"] = photometric(batch["image"], rng)
        with autocast(cfg.precision):
            loss = sample_losses(model, kind, batch, control).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step_time += time.perf_counter() - s0
        loss_sum += float(loss.detach()) * len(idx)
        seen += len(idx)
        bar.update(1)
        bar.set_postfix(train=f"{loss_sum / seen:.4f}", val=f"{prev_val:.4f}", lr=f"{lr:.2e}",
                        ips=f"{seen / max(step_time, 1e-9):.0f}", refresh=False)
    bar.close()
    return loss_sum / max(seen, 1), seen / max(step_time, 1e-9)


def _finish(cfg: TrainConfig, state: TrainState, stop_reason: str, n_train: int, n_val: int, log) -> TrainResult:
    out = Path(cfg.out)
    provenance = {
        "dataset": " + ".join(cfg.data_files),
        "dataset_sha256": state.dataset_sha256,
        "dataset_files": state.dataset_files or {cfg.data_files[0]: state.dataset_sha256},
        "seed": cfg.seed,
        "train_size": n_train,
        "val_size": n_val,
        "val_mode": cfg.val_mode,
        "augment": cfg.augment,
        "pose_head": cfg.pose_head,
        "control_loss": cfg.control_loss,
        "control_error": cfg.control_error if cfg.control_loss else None,
        "init": cfg.init,
        "init_sha256": state.init_sha256,
        "lr": cfg.lr,
        "pose_from": cfg.pose_from,
        "pose_from_sha256": state.pose_from_sha256,
        "epochs": state.epoch,
        "best_epoch": state.best_epoch,
        "best_val_loss": state.best_val,
        "stop_reason": stop_reason,
        "training_seconds": round(state.train_seconds, 1),
        "precision": cfg.precision,
        "commit": git_commit(),
        "date": _now(),
    }
    _save_atomic({"kind": cfg.model, "state_dict": state.best_state, "config": dataclasses.asdict(cfg),
                  "provenance": provenance}, out / MODEL_FILE)
    _write_json({"model": cfg.model, "config": dataclasses.asdict(cfg), "provenance": provenance}, out / "run.json")
    log(f"done ({stop_reason}): {state.epoch} epochs, best val {state.best_val:.4f} at epoch "
        f"{state.best_epoch} restored, {state.train_seconds:.0f} s -> {out / MODEL_FILE}")
    return TrainResult(out, state.epoch, state.best_epoch, state.best_val, stop_reason,
                       state.train_seconds, state.history)


def load_trained(run_dir: str | Path, role: str | None = None) -> tuple[torch.nn.Module, dict]:
    """The best model of a finished run (eval mode, float32, contiguous) and its model.pt record.

    `run_dir` may also be a policy folder: its `role` model comes back from the ONNX file, with a record
    of the same shape (follower.learn.from_onnx.load_from_policy)."""
    from follower.learn.from_onnx import is_policy_folder, load_from_policy

    if is_policy_folder(run_dir):
        try:
            return load_from_policy(run_dir, role)
        except Exception as exc:  # PolicyError, a wrong role, an int8 model
            raise TrainError(str(exc)) from None
    path = Path(run_dir) / MODEL_FILE
    if not path.exists():
        raise TrainError(f"{path}: no such file (has `follower train` finished in {run_dir}?)")
    record = torch.load(path, map_location="cpu", weights_only=False)
    model = models.build(record["kind"], record["config"].get("pose_head", "cartesian"))
    model.load_state_dict({k: v.contiguous() for k, v in record["state_dict"].items()})
    model.eval()
    return model, record
