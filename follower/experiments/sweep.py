"""R² versus training-set size (the paper's Figure 4): train M1, M2, M3 on T frames, evaluate A1, A2, A3.

For each size T and replica r the three models train on the same T frames: the subset is drawn by
follower.learn.train.subsample from the training split with the run's seed, and the seed is a function
of (sweep seed, T, r) only, so it is the same for M1, M2 and M3 and differs across replicas. The
replica's three models are then exported (follower.learn.export) and evaluated with
follower.learn.evaluation.evaluate, i.e. through ONNX Runtime exactly as the daemon runs them: export
costs about a second a model, the evaluation passes over the test frames dominate and cost the same
in PyTorch float32 (docs/experiments.md, "Sweep: timings").

Layout of the results folder (every file written atomically; what exists is done):

    sweep.json                       the sweep's configuration; a different one in the same folder is refused
    T00128/r00/m1|m2|m3/             training runs (model.pt; checkpoint.pt while training, removed after)
    T00128/r00/a1|a2|a3/             exported policies (kept for replica 0 only, for the figures)
    T00128/r00/result.json           R² per variable for A1, A2, A3 (+ RMSE, pose R², provenance)

Resuming: a replica with result.json is skipped, a model with model.pt is not retrained, and a model
killed while training resumes from its checkpoint.pt (follower.learn.train). Runs are Ray tasks when
Ray is available (one model, one thread each), else run one after the other in this process; both
paths call the same task functions.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from follower.core.jsonable import to_json
from follower.files import write_text_atomic

MODELS = ("m1", "m2", "m3")
APPROACHES = {"A1": ("m1",), "A2": ("m2",), "A3": ("m1", "m3")}
ORDERS = ("largest", "smallest")
SIZES = (128, 512, 1000, 2000, 5000, 10_000, 20_000, 50_000)


@dataclass(frozen=True)
class Preset:
    replicas: tuple[int, ...]  # per size in SIZES
    epochs_max: int
    val_sessions: int
    test_frames: int | None  # evenly spaced test frames evaluated; None = all


PRESETS = {
    # As the paper: 50, 20, 10, 5, 2, 2, 2, 2 replicas, trained to early stopping, every test frame.
    "paper": Preset((50, 20, 10, 5, 2, 2, 2, 2), epochs_max=200, val_sessions=6, test_frames=None),
    # About an hour on 2 cores (estimate(): docs/experiments.md): 14 replicas, at most 8 epochs,
    # 2 validation users instead of 6, a tenth of the test frames.
    "quick": Preset((3, 3, 2, 2, 1, 1, 1, 1), epochs_max=8, val_sessions=2, test_frames=2700),
}

# Measured on this 2-core machine, one thread per model (docs/experiments.md "Sweep: timings"):
# training images/s with flip + photometric augmentation (runs/rich/*/train.log), validation and
# ONNX test evaluation frames/s, loading the training data, export.
RATE = {"m1": 290.0, "m2": 260.0, "m3": 12_000.0}
VAL_RATE = 850.0
TEST_RATE = 200.0
LOAD_S = 15.0
EXPORT_S = 3.0  # per policy (a replica exports three)


class SweepError(Exception):
    """A sweep that cannot start: the message says why."""


@dataclass(frozen=True)
class SweepConfig:
    data: str
    test_data: str
    out: str
    sizes: tuple[int, ...] = SIZES
    replicas: tuple[int, ...] = PRESETS["paper"].replicas
    seed: int = 0
    epochs_max: int = 200
    val_mode: str = "sessions"
    val_sessions: int = 6
    val_frames: int = 13_000
    augment: str = "photometric"  # image models only; M3 has no image
    pose_head: str = "polar"  # M1's output encoding: the shipped recipe's (docs/learning.md); "cartesian" is the paper's
    test_frames: int | None = None

    # What makes a finished run valid for this sweep; sizes and replicas may grow between runs.
    def identity(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("out", "sizes", "replicas"):
            d.pop(k)
        d["data"] = str(Path(self.data).resolve())
        d["test_data"] = str(Path(self.test_data).resolve())
        return d


def run_seed(seed: int, size: int, replica: int) -> int:
    """The seed of replica `replica` at size `size`: it draws the subset, the initial weights, the order."""
    return int(np.random.SeedSequence([seed, size, replica]).generate_state(1)[0])


def replica_dir(cfg: SweepConfig, size: int, replica: int) -> Path:
    return Path(cfg.out) / f"T{size:05d}" / f"r{replica:02d}"


def train_config(cfg: SweepConfig, size: int, replica: int, model: str):
    from follower.learn.train import TrainConfig

    return TrainConfig(model=model, data=cfg.data, out=str(replica_dir(cfg, size, replica) / model), size=size,
                       seed=run_seed(cfg.seed, size, replica), val_mode=cfg.val_mode, val_sessions=cfg.val_sessions,
                       val_frames=cfg.val_frames, epochs_max=cfg.epochs_max,
                       augment=cfg.augment if model != "m3" else "none",
                       pose_head=cfg.pose_head if model == "m1" else "cartesian", threads=1)


def training_subset(tc) -> list[tuple[str, np.ndarray]]:
    """The training frames `follower.learn.train.train` uses for config `tc` (the same two calls)."""
    from follower.dataset import Dataset, split
    from follower.learn.train import subsample

    with Dataset(tc.data) as ds:
        sp = split(ds, val_frames=tc.val_frames, val_mode=tc.val_mode, val_sessions=tc.val_sessions, seed=tc.split_seed)
    return subsample(sp.train, tc.size, tc.seed)


def subset_digest(index) -> str:
    h = hashlib.sha256()
    for session, rows in index:
        h.update(session.encode() + b"\0" + np.asarray(rows, dtype=np.int64).tobytes())
    return h.hexdigest()[:16]


def runs(cfg: SweepConfig) -> list[tuple[int, int]]:
    return [(size, r) for size, n in zip(cfg.sizes, cfg.replicas) for r in range(n)]


def _write_json(obj, path: Path) -> None:
    write_text_atomic(path, to_json(obj, indent=2) + "\n")


# --- the two task functions (a Ray task each, or plain calls) --------------------------------------


def _one_thread() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)


def train_task(tc) -> dict:
    """Train one model (or find it trained); returns its provenance."""
    from follower.learn.train import CHECKPOINT, MODEL_FILE, train

    out = Path(tc.out)
    if not ((out / MODEL_FILE).exists() and (out / "run.json").exists()):  # else: resumes, or finishes at once
        _one_thread()
        train(tc, progress=False, echo=None)
        (out / CHECKPOINT).unlink(missing_ok=True)  # model.pt is the result; the resume state is 4x its size
    return json.loads((out / "run.json").read_text())["provenance"]


def eval_task(cfg: SweepConfig, size: int, replica: int, *trained: dict) -> dict:
    """Export the replica's A1, A2, A3 and evaluate them on the test file; writes result.json."""
    from follower.learn.evaluation import evaluate
    from follower.learn.export import export_policy

    folder = replica_dir(cfg, size, replica)
    done = folder / "result.json"
    if done.exists():
        return json.loads(done.read_text())
    _one_thread()
    t0 = time.perf_counter()
    policies = []
    for approach, roles in APPROACHES.items():
        out = folder / approach.lower()
        if not (out / "policy.toml").exists():
            export_policy(approach, {m: folder / m for m in roles}, out, data=cfg.test_data, metrics=False,
                          echo=lambda *_: None)
        policies.append(out)
    export_s = time.perf_counter() - t0
    ev = evaluate(cfg.test_data, policies, split_name="all", max_frames=cfg.test_frames, progress=False)
    tc = train_config(cfg, size, replica, "m1")
    result = {
        "size": size, "replica": replica, "seed": tc.seed, "subset": subset_digest(training_subset(tc)),
        "frames": ev.frames, "r2": ev.r2, "rmse": ev.rmse, "pose_r2": ev.pose_r2, "per_session": ev.per_session,
        "training": dict(zip(MODELS, trained)), "export_seconds": round(export_s, 1),
        "eval_seconds": round(time.perf_counter() - t0 - export_s, 1),
    }
    _write_json(result, done)
    if replica > 0:  # one replica per size keeps its policies (the figures); the rest would be GBs
        for p in policies:
            shutil.rmtree(p, ignore_errors=True)
    return result


# --- estimate, scheduling, progress --------------------------------------------------------------


def task_seconds(cfg: SweepConfig, size: int, model: str | None) -> float:
    """Estimated seconds of one task on one core (model None: the replica's evaluation)."""
    if model is None:
        frames = cfg.test_frames or 21_600  # data/test-users.h5: 12 users x 1 min
        return 3 * EXPORT_S + 3 * frames / TEST_RATE  # A3 runs M1 again
    val = cfg.val_sessions * 1350 if cfg.val_mode == "sessions" else cfg.val_frames  # 45-s users at 30 fps
    epochs = min(cfg.epochs_max, 60)  # uncapped runs stop early; 60 is a guess for the paper preset
    if model == "m3":  # no images to load or validate on
        return LOAD_S / 3 + epochs * (size + val) / RATE["m3"]
    return LOAD_S + epochs * (size / RATE[model] + val / VAL_RATE)


def estimate(cfg: SweepConfig, workers: int) -> float:
    """Estimated wall seconds of the runs not yet finished, on `workers` cores."""
    total = 0.0
    for size, r in runs(cfg):
        folder = replica_dir(cfg, size, r)
        if (folder / "result.json").exists():
            continue
        total += task_seconds(cfg, size, None)
        total += sum(task_seconds(cfg, size, m) for m in MODELS if not (folder / m / "model.pt").exists())
    return total / max(workers, 1)


def _check(cfg: SweepConfig) -> None:
    if len(cfg.sizes) != len(cfg.replicas):
        raise SweepError(f"{len(cfg.sizes)} sizes but {len(cfg.replicas)} replica counts")
    for p in (cfg.data, cfg.test_data):
        if not Path(p).is_file():
            raise SweepError(f"{p}: no such file")
    from follower.dataset import Dataset, held_out, split

    with Dataset(cfg.data) as ds:  # refuse what training would refuse now, not hours into the sweep
        if held_out(ds.attrs):
            raise SweepError(f"{cfg.data} is {held_out(ds.attrs)}: never train on it")
        sp = split(ds, val_frames=cfg.val_frames, val_mode=cfg.val_mode, val_sessions=cfg.val_sessions)
    available = sp.count(sp.train)
    if max(cfg.sizes) > available:
        raise SweepError(f"size {max(cfg.sizes)} exceeds the {available} training frames of {cfg.data}")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    record = out / "sweep.json"
    if record.exists():
        old = json.loads(record.read_text())["identity"]
        if old != cfg.identity():
            diff = {k: (old.get(k), v) for k, v in cfg.identity().items() if old.get(k) != v}
            raise SweepError(f"{out} holds another sweep (there vs now: {diff}); use another --out")
    _write_json({"identity": cfg.identity(), "sizes": cfg.sizes, "replicas": cfg.replicas}, record)


def sweep(cfg: SweepConfig, *, ray_address: str | None = None, use_ray: bool = True, workers: int | None = None,
          progress: bool = True, echo=print, command: str | None = None, order: str = "largest") -> list[dict]:
    """Run (or finish) the sweep; returns every replica's result, in order.

    `order` is the order the replicas start in: "largest" T first, so that on a cluster the long 50k runs
    do not start last and leave the other cores idle; "smallest" first, so that a run stopped early on a
    small machine has finished as many replicas as it could.

    `command`, the command line, is written into the folder once the configuration is accepted (not at
    the end: a long sweep is often stopped, and its partial results are reported with the command that
    resumes it).
    """
    from tqdm import tqdm

    from follower.experiments import COMMAND_FILE

    if order not in ORDERS:
        raise SweepError(f"order must be one of {ORDERS}, got {order!r}")
    _check(cfg)
    if command:
        (Path(cfg.out) / COMMAND_FILE).write_text(command + "\n")
    if use_ray:
        try:
            import ray  # noqa: F401
        except ImportError:
            echo("note: ray is not installed (pip install 'follower[ray]'): running the runs one after the other")
            use_ray = False
    workers = workers or (os.cpu_count() or 1) if use_ray else 1
    todo = runs(cfg)
    cost = {(s, r): task_seconds(cfg, s, None) + sum(task_seconds(cfg, s, m) for m in MODELS) for s, r in todo}
    done = [k for k in todo if (replica_dir(cfg, *k) / "result.json").exists()]
    echo(f"{len(todo)} replicas ({3 * len(todo)} models), {len(done)} already done; estimated "
         f"{estimate(cfg, workers) / 60:.0f} min on {workers} worker{'s' * (workers > 1)} ({'Ray' if use_ray else 'no Ray'})")
    # The bar advances by each replica's estimated cost, so its ETA weighs a 50k run more than a 128 one.
    bar = tqdm(total=round(sum(cost.values())), disable=not progress, dynamic_ncols=True, desc="sweep",
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix} [{elapsed}<{remaining}]")
    finished, t0 = 0, time.monotonic()
    left = sum(cost[k] for k in todo if k not in done)

    def tick(key, resumed=False):
        nonlocal finished, left
        finished += 1
        bar.update(round(cost[key]))
        bar.set_postfix_str(f"{finished}/{len(todo)} replicas, last T={key[0]} r{key[1]}")
        if not resumed:
            left -= cost[key]
            if not progress:  # a log gets one line per replica instead of the bar
                spent = time.monotonic() - t0
                rate = spent / max(sum(cost[k] for k in todo if k not in done) - left, 1e-9)
                echo(f"done T={key[0]} r{key[1]} ({finished}/{len(todo)}), {spent / 60:.1f} min, "
                     f"about {left * rate / 60:.0f} min left")

    for key in done:
        tick(key, resumed=True)
    results = {}
    pending = sorted((k for k in todo if k not in done), key=lambda k: -k[0] if order == "largest" else k[0])
    try:
        if use_ray:
            results = _ray_run(cfg, pending, ray_address, workers, tick)
        else:
            for size, r in pending:
                trained = [train_task(train_config(cfg, size, r, m)) for m in MODELS]
                results[(size, r)] = eval_task(cfg, size, r, *trained)
                tick((size, r))
    finally:
        bar.close()
    return [results.get(k) or json.loads((replica_dir(cfg, *k) / "result.json").read_text()) for k in todo]


def _ray_run(cfg, pending, address, workers, tick) -> dict:
    import ray

    if not ray.is_initialized():
        if address:
            try:
                ray.init(address=address, log_to_driver=False)
            except Exception as exc:  # Ray's own errors are many and multi-line
                raise SweepError(f"--ray-address {address}: cannot connect ({' '.join(str(exc).split())[:200]})") from None
        else:  # a local Ray sized to this machine; one core per task
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    train_remote = ray.remote(num_cpus=1, max_retries=0)(train_task)
    eval_remote = ray.remote(num_cpus=1, max_retries=0)(eval_task)
    refs = {}
    for size, r in pending:  # Ray starts tasks about in the order they are submitted
        trained = [train_remote.remote(train_config(cfg, size, r, m)) for m in MODELS]
        refs[eval_remote.remote(cfg, size, r, *trained)] = (size, r)
    results, waiting = {}, list(refs)
    while waiting:
        ready, waiting = ray.wait(waiting, num_returns=1)
        key = refs[ready[0]]
        try:
            results[key] = ray.get(ready[0])
        except ray.exceptions.RayTaskError as exc:  # the task's own error, as the sequential path raises it
            raise (exc.cause if isinstance(exc.cause, Exception) else exc) from None
        tick(key)
    return results


# --- summary ---------------------------------------------------------------------------------------


def load_results(out: str | Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(Path(out).glob("T*/r*/result.json"))]


def summary(results: list[dict]) -> dict:
    """size -> approach -> variable -> {mean, std, min, max, n}."""
    from follower.core.types import CONTROL_FIELDS

    table: dict = {}
    for res in results:
        for a, r2 in res["r2"].items():
            for v in CONTROL_FIELDS:
                table.setdefault(res["size"], {}).setdefault(a, {}).setdefault(v, []).append(r2[v])
    return {size: {a: {v: {"mean": float(np.mean(x)), "std": float(np.std(x)), "min": float(np.min(x)),
                           "max": float(np.max(x)), "n": len(x)} for v, x in by_var.items()}
                   for a, by_var in by_a.items()} for size, by_a in sorted(table.items())}


def table_md(results: list[dict]) -> str:
    from follower.core.types import CONTROL_FIELDS

    s = summary(results)
    lines = ["R² on the test file per training size T: mean ± std over replicas (n).", "",
             "| T | approach | n | " + " | ".join(CONTROL_FIELDS) + " |", "|" + " --- |" * (3 + len(CONTROL_FIELDS))]
    for size, by_a in s.items():
        for a in ("A1", "A2", "A3", "mean"):
            if a in by_a:
                cells = [f"{by_a[a][v]['mean']:.3f} ± {by_a[a][v]['std']:.3f}" for v in CONTROL_FIELDS]
                lines.append(f"| {size} | {a} | {by_a[a][CONTROL_FIELDS[0]]['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
