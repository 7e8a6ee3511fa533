"""`follower experiments ...`: the paper's experiments."""

from __future__ import annotations

import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("experiments", help="the paper's experiments (R² per variable, ...)")
    esub = p.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    r2 = esub.add_parser("r2", help="R² and RMSE per control variable for policies and the mean predictor")
    r2.add_argument("--data", required=True, help="dataset HDF5 file")
    r2.add_argument("--policies", nargs="+", required=True, help="policy folders, e.g. policies/a1 policies/a2")
    r2.add_argument("--split", choices=["test", "all"], default="test",
                    help="test: the file's test sessions; all: every session (data recorded separately)")
    r2.add_argument("--out", type=Path, required=True, help="folder for r2.md, r2.json, r2.png")
    r2.set_defaults(handler=_r2)
    cl = esub.add_parser("closed-loop", help="fly each policy through the daemon in the simulated world")
    cl.add_argument("--policies", nargs="+", required=True, help="policy folders")
    cl.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    cl.add_argument("--seconds", type=float, default=48.0, help="per flight (two cycles of the scripted user)")
    cl.add_argument("--out", type=Path, required=True, help="folder for closed_loop.md/.json, trajectories.png")
    cl.set_defaults(handler=_closed_loop)


def _r2(args) -> int:
    from follower.experiments.r2 import evaluate, table, write
    from follower.learn.dataset import DatasetError
    from follower.policy.base import PolicyError
    from follower.policy.onnx import ModelError

    try:
        ev = evaluate(args.data, args.policies, split_name=args.split)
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
        results = run(args.policies, args.seeds, args.seconds, args.out)
    except (PolicyError, ModelError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(table(results), end="")
    print(f"wrote {args.out / 'closed_loop.md'}, {args.out / 'closed_loop.json'}, {args.out / 'trajectories.png'}")
    return 0
