"""Ablation of M1's learning recipe: each change of docs/learning.md added in turn, scored on unseen users.

    nice python -m bench ablation --data data/synth-60.h5 --test data/test-users.h5 \
        [--size 5000] [--epochs-max 20] [--threads 1] [--out runs/ablation] [--only NAME ...] [--json PATH]

A diagnostic (docs/learning.md cites its figures): A1 = C(M1), at a reduced frame budget, scored on the
standard unseen-user test set.

Variants (cumulative, in this order):
  paper       frame validation (13,000 random frames of the training users), flip only, x/y/z/theta head
  +users      validation and early stopping on 6 held-out users instead
  +photo      photometric augmentation
  +polar      range/bearing/z/theta head with the wrap-aware theta loss (the shipped recipe)

Every variant trains on `--size` frames drawn at random (seed 0) from its training split, from the same
initial weights (seed 0). The "paper" variant's split is frame-random over all 60 users, so it trains
on frames of the 6 users the other variants hold out for validation: if anything that favours it. Each
run is a normal
`follower train` folder (resumable: run the command again after a kill); each is then exported as an
A1 policy and evaluated on every frame of --test. Prints a table and writes OUT/ablation.md and
OUT/ablation.json: R² of ax, ay, vz, wz (pooled, and the median user), M1's pose R², epochs, seconds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from bench import data_file, positive, standalone
from follower.core.types import CONTROL_FIELDS, POSE_FIELDS
from follower.learn.evaluation import PAPER_R2, evaluate
from follower.learn.export import export_policy
from follower.learn.train import TrainConfig, train

VARIANTS = {
    "paper": dict(val_mode="frames", augment="none", pose_head="cartesian"),
    "+users": dict(val_mode="sessions", augment="none", pose_head="cartesian"),
    "+photo": dict(val_mode="sessions", augment="photometric", pose_head="cartesian"),
    "+polar": dict(val_mode="sessions", augment="photometric", pose_head="polar"),
}
VAL_SESSIONS = 6
KIND = "diagnostic"


def run_variant(name: str, args, out: Path) -> dict:
    v = VARIANTS[name]
    folder = out / name.lstrip("+")
    cfg = TrainConfig(model="m1", data=str(args.data), out=str(folder), size=args.size, seed=0,
                      val_sessions=VAL_SESSIONS, epochs_max=args.epochs_max, threads=args.threads, **v)
    t0 = time.perf_counter()
    result = train(cfg, progress=not args.no_progress, echo=print)
    policy = out / "policies" / name.lstrip("+")
    export_policy("A1", {"m1": folder}, policy, metrics=False, echo=lambda line: None)
    ev = evaluate(args.test, [policy], split_name="all", progress=not args.no_progress)
    per_user = ev.per_session["A1"]
    return {
        "variant": name, **v, "epochs": result.epochs, "best_epoch": result.best_epoch,
        "train_seconds": result.train_seconds, "wall_seconds": time.perf_counter() - t0,
        "r2": ev.r2["A1"], "r2_median_user": {k: float(np.median([u[k] for u in per_user.values()])) for k in CONTROL_FIELDS},
        "pose_r2": ev.pose_r2["A1"],
    }


def markdown(rows: list[dict], args) -> str:
    lines = [f"M1 on {args.size} training frames of {args.data} (at most {args.epochs_max} epochs), A1 = C(M1) "
             f"scored on every frame of {args.test}. R² pooled (median user).", "",
             "| variant | " + " | ".join(CONTROL_FIELDS) + " | pose " + " / ".join(POSE_FIELDS) + " | epochs (best) |",
             "|" + " --- |" * (len(CONTROL_FIELDS) + 3)]
    for r in rows:
        cells = [f"{r['r2'][k]:.2f} ({r['r2_median_user'][k]:.2f})" for k in CONTROL_FIELDS]
        pose = " / ".join(f"{r['pose_r2'][k]:.2f}" for k in POSE_FIELDS)
        lines.append(f"| {r['variant']} | " + " | ".join(cells) + f" | {pose} | {r['epochs']} ({r['best_epoch']}) |")
    lines.append("| paper (real data, 50k) | " + " | ".join(f"{PAPER_R2[k]:.2f}" for k in CONTROL_FIELDS) + " | | |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=data_file, required=True)
    parser.add_argument("--test", type=data_file, required=True)
    parser.add_argument("--size", type=positive(int), default=5000)
    parser.add_argument("--epochs-max", type=positive(int), default=20)
    parser.add_argument("--threads", type=positive(int), default=1)
    parser.add_argument("--out", type=Path, default=Path("runs/ablation"))
    parser.add_argument("--only", nargs="+", choices=list(VARIANTS), help="run these variants only")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "ablation.json"
    done = json.loads(results_path.read_text()) if results_path.exists() else {}
    for name in args.only or VARIANTS:
        done[name] = run_variant(name, args, args.out)
        results_path.write_text(json.dumps(done, indent=2) + "\n")
    rows = [done[n] for n in VARIANTS if n in done]
    text = markdown(rows, args)
    (args.out / "ablation.md").write_text(text)
    print(text)
    return {r["variant"]: {"r2": r["r2"], "median_user_r2": r["r2_median_user"], "pose_r2": r["pose_r2"],
                           "epochs_count": r["epochs"], "best_epoch_count": r["best_epoch"],
                           "train_s": r["train_seconds"], "wall_s": r["wall_seconds"]} for r in rows}


if __name__ == "__main__":
    sys.exit(standalone(__file__))
