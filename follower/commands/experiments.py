"""`follower experiments ...`: the paper's experiments."""

from __future__ import annotations

import sys

from follower.commands.args import SEED, InputDir, InputFile, OutputDir, add_force, seconds


R2_OUTPUTS = ("r2.md", "r2.json", "r2-details.json", "r2.png")
CLOSED_LOOP_OUTPUTS = ("closed_loop.md", "closed_loop.json", "trajectories.png")


def register(sub) -> None:
    p = sub.add_parser("experiments", help="the paper's experiments (R² per variable, ...)")
    esub = p.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    r2 = esub.add_parser("r2", help="R² and RMSE per control variable for policies and the mean predictor")
    r2.add_argument("--data", required=True, type=InputFile(), help="dataset HDF5 file")
    r2.add_argument("--policies", nargs="+", required=True, type=InputDir(), help="policy folders, e.g. policies/a1 policies/a2")
    r2.add_argument("--split", choices=["test", "all"], default="test",
                    help="test: the file's test sessions; all: every session (data recorded separately)")
    r2.add_argument("--out", type=OutputDir(*R2_OUTPUTS), required=True, help="folder for r2.md, r2.json, r2.png")
    add_force(r2, "outputs in --out")
    r2.set_defaults(handler=_r2)
    cl = esub.add_parser("closed-loop", help="fly each policy through the daemon in the simulated world")
    cl.add_argument("--policies", nargs="+", required=True, type=InputDir(), help="policy folders")
    cl.add_argument("--seeds", nargs="+", type=SEED, default=[0, 1, 2])
    # Longer than the engage delay (follower.experiments.closed_loop.ENGAGE_AT), or nothing is measured.
    cl.add_argument("--seconds", type=seconds(1.0, 3600.0, above=False), default=48.0,
                    help="per flight (48: two cycles of the scripted user)")
    cl.add_argument("--out", type=OutputDir(*CLOSED_LOOP_OUTPUTS), required=True,
                    help="folder for closed_loop.md/.json, trajectories.png")
    add_force(cl, "outputs in --out")
    cl.set_defaults(handler=_closed_loop)


def _r2(args) -> int:
    from follower.experiments.r2 import evaluate, table, write
    from follower.learn.dataset import DatasetError
    from follower.policy.base import PolicyError
    from follower.policy.onnx import ModelError

    from follower.commands.learn import warn_unchecked

    try:
        warn_unchecked(args.data)
        # A progress bar only on a terminal: in a log it would wrap the one-line error in bar lines.
        ev = evaluate(args.data, args.policies, split_name=args.split, progress=sys.stderr.isatty())
    except (DatasetError, PolicyError, ModelError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    write(ev, args.out)
    print(table(ev), end="")
    print(f"wrote {args.out / 'r2.md'}, {args.out / 'r2.json'}, {args.out / 'r2.png'}")
    return 0


def _closed_loop(args) -> int:
    from follower.experiments.closed_loop import run, table
    from follower.policy.base import PolicyError
    from follower.policy.onnx import ModelError

    try:
        results = run(args.policies, args.seeds, args.seconds, args.out, progress=sys.stderr.isatty())
    except (PolicyError, ModelError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(table(results), end="")
    print(f"wrote {args.out / 'closed_loop.md'}, {args.out / 'closed_loop.json'}, {args.out / 'trajectories.png'}")
    return 0
