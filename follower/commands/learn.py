"""`follower train` and `follower export`: learn M1/M2/M3 from a dataset; ship them as a policy folder.

    follower train --model m1 --data data/synth.h5 --out runs/m1 [--size T] [--seed S] [--time-budget MIN]
    follower export runs/m1 --out policies/a1                      # A1 = M1 + controller C
    follower export runs/m2 --out policies/a2                      # A2 = M2
    follower export --approach A3 --m1 runs/m1 --m3 runs/m3 --out policies/a3
    follower quantize policies/a1 --calibration data/synth-60.h5 --out policies/a1-int8   # int8 M1/M2
    follower view-head policies/a1 --data data/view-120.h5 --out runs/a1-view   # M1 says when the head is out of view

Running the same `train` command again resumes from DIR/checkpoint.pt.
"""

from __future__ import annotations

import sys

from follower.commands.args import SEED, InputDir, InputFile, Number, OutputDir, add_force, count, simple_name


def register(sub) -> None:
    p = sub.add_parser("train", help="train M1, M2 or M3 with the paper's procedure (resumable)")
    p.add_argument("--model", required=True, choices=["m1", "m2", "m3"])
    p.add_argument("--data", required=True, type=InputFile(), nargs="+", metavar="FILE",
                   help="dataset HDF5 file; several: the first one's split (test, validation users), the others' "
                        "users added to training")
    # No --force: an existing run folder is resumed, or refused if it holds another run (train.train).
    p.add_argument("--out", required=True, type=OutputDir(), help="run folder (checkpoint, model.pt, logs)")
    p.add_argument("--size", type=count(), default=None, help="train on T frames drawn at random (seeded)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--val-mode", choices=["frames", "sessions"], default="frames",
                   help="validation: random frames of the training sessions (paper) or whole sessions")
    p.add_argument("--val-frames", type=count(), default=13_000)
    p.add_argument("--val-sessions", type=count(1, 10_000), default=2, help="--val-mode sessions: users held out")
    p.add_argument("--augment", choices=["none", "photometric"], default="none",
                   help="photometric: random exposure, contrast, white balance, gamma, saturation, noise (not the paper's)")
    p.add_argument("--pose-head", choices=["cartesian", "polar"], default="cartesian",
                   help="M1's outputs: x, y, z, theta (paper) or range, bearing, z, theta with a wrap-aware loss")
    p.add_argument("--control-loss", type=Number(float, 0, 100), default=0.0, metavar="W",
                   help="m1: add W times controller C's error on M1's pose (--control-error) to the loss, so "
                        "that M1 learns the pose that makes A1's commands right (not the paper's; 0: off)")
    p.add_argument("--control-error", choices=["abs", "r2"], default="abs",
                   help="--control-loss's error: abs, summed in SI units; r2, squared over each command's "
                        "variance (the sum of 1 - R²)")
    p.add_argument("--init", type=InputDir(), default=None, metavar="RUN",
                   help="start from the best weights of this finished run, or this policy folder's model, of "
                        "the same kind (a warm start)")
    p.add_argument("--pose-from", type=InputDir(), default=None, metavar="POLICY",
                   help="m3: learn from this policy's M1 estimates on the data's images instead of the true "
                        "poses (not the paper's); use data of users that M1 never saw")
    p.add_argument("--lr", type=Number(float, 0, 1, above=True), default=1e-3,
                   help="Adam's initial learning rate (the paper's 1e-3; lower for a warm start)")
    p.add_argument("--time-budget", type=Number(float, 0, 10080, "min", above=True), default=None, metavar="MIN",
                   help="stop before an epoch that would exceed MIN minutes of training in this folder")
    p.add_argument("--epochs-max", type=count(1, 100_000), default=200)
    p.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto",
                   help="auto: bf16 autocast for M1/M2 (measured fastest), fp32 for M3")
    p.add_argument("--threads", type=count(1, 1024), default=2)
    p.add_argument("--no-progress", action="store_true", help="no progress bar (log lines only)")
    p.set_defaults(handler=_train)

    e = sub.add_parser("export", help="export trained runs to a policy folder (ONNX + policy.toml + model card)")
    e.add_argument("run", nargs="?", type=InputDir(), help="a run folder (its model decides the approach: m1 -> A1, m2 -> A2)")
    e.add_argument("--approach", choices=["A1", "A2", "A3"])
    e.add_argument("--m1", type=InputDir(), help="run folder of M1, or a policy folder holding one (A1, A3)")
    e.add_argument("--m2", type=InputDir(), help="run folder of M2, or a policy folder holding one (A2)")
    e.add_argument("--m3", type=InputDir(), help="run folder of M3, or a policy folder holding one (A3)")
    # "*": export replaces the folder whole, so an existing one (a policy or anything else) needs --force.
    e.add_argument("--out", required=True, type=OutputDir("*"), help="policy folder, e.g. policies/a1")
    add_force(e, "the --out folder")
    e.add_argument("--name", type=simple_name, help="policy name (default: the folder's name)")
    e.add_argument("--description", help="one line for the manifest")
    e.add_argument("--data", type=InputFile(), help="dataset for the parity check and metrics (default: the one trained on)")
    e.add_argument("--test-data", type=InputFile(),
                   help="evaluate on every session of this file instead (the standard unseen-user test set)")
    e.add_argument("--parity-frames", type=count(1, 100_000), default=64)
    e.add_argument("--eval-max", type=count(), default=None, help="evaluate R² on at most this many test frames")
    e.add_argument("--no-metrics", action="store_true", help="skip the test-set R² evaluation")
    e.add_argument("--mirror-average", action="store_true",
                   help="M1 (A1, A3) or M2 (A2) also sees each frame mirrored and the two answers are averaged "
                        "(one more run a tick; not the paper's)")
    e.set_defaults(handler=_export)

    q = sub.add_parser("quantize", help="an int8 policy folder from an fp32 one (static QDQ, calibrated on training frames)")
    q.add_argument("policy", type=InputDir(), help="the fp32 policy folder, e.g. policies/a1")
    q.add_argument("--calibration", required=True, type=InputFile(),
                   help="dataset whose training sessions calibrate the activations (never the test set)")
    q.add_argument("--out", required=True, type=OutputDir("*"), help="the int8 policy folder, e.g. policies/a1-int8")
    add_force(q, "the --out folder")
    q.add_argument("--frames", type=count(1, 100_000), default=1024, help="calibration frames, spread over the sessions")
    q.add_argument("--method", choices=["auto", "minmax", "percentile", "entropy"], default="auto",
                   help="how activation ranges are chosen (auto: minmax or percentile, whichever is closer to fp32)")
    q.add_argument("--name", type=simple_name, help="policy name (default: the folder's name)")
    q.set_defaults(handler=_quantize)

    r = sub.add_parser("remeasure", help="measure policies anew on a test set of unseen users: their [metrics] and model cards")
    r.add_argument("policy", type=InputDir(), nargs="+", help="policy folders, e.g. policies/a1 policies/a2")
    r.add_argument("--test-data", required=True, type=InputFile(), help="the unseen users, e.g. data/test-users.h5")
    r.set_defaults(handler=_remeasure)

    v = sub.add_parser("view-head", help="a policy whose M1 also says whether the head is in view (follower.learn.view)")
    v.add_argument("policy", type=InputDir(), help="the fp32 policy folder whose M1 gets the head, e.g. policies/a1")
    v.add_argument("--data", required=True, type=InputFile(), nargs="+", metavar="FILE",
                   help="dataset of users to fit on, best ones M1 never trained on (never the standard test set); "
                        "several: the first one's users held out, the others' added")
    v.add_argument("--out", required=True, type=OutputDir("*"), help="the new policy folder")
    add_force(v, "the --out folder")
    v.add_argument("--val-users", type=count(0, 1000), default=12, help="users held out to choose the head on")
    v.add_argument("--test-data", type=InputFile(), help="unseen users to measure the new policy on ([metrics])")
    v.add_argument("--features", choices=["pooled", "bands"], default="pooled",
                   help="what of M1's the head reads: its 256 pooled features, or its last feature map in 3 vertical bands")
    v.add_argument("--name", type=simple_name, help="policy name (default: the folder's name)")
    v.set_defaults(handler=_view_head)


def warn_unchecked(path) -> None:
    """A dataset written before checksums reads, but says once that corruption would go unseen."""
    from follower.dataset import Dataset

    with Dataset(path) as ds:
        note = ds.integrity_note()
    if note:
        print(f"warning: {note}", file=sys.stderr)


def _train(args) -> int:
    from follower.dataset import DatasetError
    from follower.learn.train import TrainConfig, TrainError, train

    try:
        cfg = TrainConfig(
            model=args.model, data=[str(d) for d in args.data], out=str(args.out), size=args.size, seed=args.seed,
            val_mode=args.val_mode, val_frames=args.val_frames, val_sessions=args.val_sessions, augment=args.augment,
            pose_head=args.pose_head, control_loss=args.control_loss, control_error=args.control_error, init=str(args.init) if args.init else None,
            pose_from=str(args.pose_from) if args.pose_from else None, time_budget_min=args.time_budget,
            epochs_max=args.epochs_max, precision=args.precision, threads=args.threads, lr=args.lr,
        )
    except TrainError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        from tqdm import tqdm

        for path in args.data:
            warn_unchecked(path)
        result = train(cfg, progress=not args.no_progress, echo=tqdm.write)
    except (TrainError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{result.out}: {result.epochs} epochs ({result.stop_reason}), best val {result.best_val:.4f} "
          f"at epoch {result.best_epoch}, {result.train_seconds:.0f} s")
    return 0


def _export(args) -> int:
    from follower.dataset import DatasetError
    from follower.learn.export import ExportError, export_policy, runs_from_args

    try:
        approach, runs = runs_from_args(args.approach, args.run, m1=args.m1, m2=args.m2, m3=args.m3)
        manifest = export_policy(
            approach, runs, args.out, name=args.name, description=args.description, data=args.data,
            parity_frames=args.parity_frames, metrics=not args.no_metrics, eval_max=args.eval_max,
            test_data=args.test_data, mirror_average=args.mirror_average,
        )
    except (ExportError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.out}: policy {manifest.name!r} ({manifest.approach}) exported")
    return 0


def _view_head(args) -> int:
    from follower.dataset import DatasetError
    from follower.learn.view import ViewError, fit_view_head

    try:
        manifest = fit_view_head(args.policy, args.out, data=args.data, test_data=args.test_data,
                                 val_users=args.val_users, features=args.features, name=args.name)
    except (ViewError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    v = manifest.view
    print(f"{args.out}: policy {manifest.name!r} ({manifest.approach}) with a view head of {v.hidden} hidden units, "
          f"turn rate {v.turn_rate} rad/s")
    return 0


def _remeasure(args) -> int:
    from follower.dataset import DatasetError
    from follower.learn.export import ExportError, remeasure

    for folder in args.policy:
        try:
            remeasure(folder, args.test_data)
        except (ExportError, DatasetError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    return 0


def _quantize(args) -> int:
    import logging

    from follower.dataset import DatasetError
    from follower.learn.quantize import QuantizeError, quantize_policy

    logging.getLogger().setLevel(logging.ERROR)  # the quantizer warns per tensor about BatchNorm axes
    try:
        manifest = quantize_policy(args.policy, args.out, calibration=args.calibration, frames=args.frames,
                                   method=args.method, name=args.name)
    except (QuantizeError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    c = manifest.quantization.calibration
    print(f"{args.out}: policy {manifest.name!r} ({manifest.approach}, int8 {sorted(manifest.quantization.source_sha256)}) "
          f"calibrated on {c.frames} frames of {c.sessions} training sessions of {c.dataset}")
    return 0
