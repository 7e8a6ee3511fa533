"""`follower bench ...`: the benchmarks of a source checkout (bench/), their figures printed and as JSON.

    follower bench --list
    follower bench NAME [--json PATH] [--force] [ARGS...]      e.g. follower bench inference --json runs/inference.json

The same as `python -m bench ...` in the checkout this package runs from (bench/__init__.py: the
harness and the JSON it writes); `follower bench latency` is bench/glass_latency.py.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from follower.commands.args import simple_name


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks, from a source checkout: figures printed, and as JSON",
                       description="Run a benchmark of bench/ (--list lists them). Options after NAME are the "
                                   "benchmark's own, besides --json PATH (write the run's record, a common "
                                   "JSON schema) and --force (replace it).")
    p.add_argument("--list", action="store_true", help="list the benchmarks, one line each")
    p.add_argument("name", nargs="?", type=simple_name, metavar="NAME", help="the benchmark (see --list)")
    p.add_argument("args", nargs=argparse.REMAINDER, metavar="ARGS",
                   help="--json PATH, --force, and the benchmark's own arguments (follower bench NAME --help)")
    p.set_defaults(handler=_bench)


def _bench(args) -> int:
    if args.name is None and not args.list:
        print("follower bench: error: give a benchmark's name, or --list", file=sys.stderr)
        return 2
    return _run_bench(["--list"] if args.name is None else [args.name, *args.args])


def _run_bench(argv: list[str]) -> int:
    """`python -m bench ARGV` in the checkout this package runs from: the benchmarks start the simulated
    vehicles and the daemon as tests/hil does, so they need the checkout, not only the installed package."""
    root = Path(__file__).resolve().parents[2]
    if not (root / "bench" / "__init__.py").is_file():
        print(f"error: follower bench runs the benchmarks of a source checkout; there is no {root / 'bench'}",
              file=sys.stderr)
        return 2
    sys.stdout.flush()
    return subprocess.run([sys.executable, "-m", "bench", *argv], cwd=root).returncode
