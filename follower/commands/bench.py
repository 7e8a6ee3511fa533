"""`follower bench ...`: benchmarks of a source checkout (bench/), their figures printed and as JSON."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from follower.commands.args import OutputFile, add_force, seconds, simple_name

LATENCY_PATHS = ("rtsp", "sdp", "inproc")


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks, from a source checkout: figures printed, and as JSON")
    bsub = p.add_subparsers(dest="benchmark", metavar="BENCHMARK", required=True)
    lat = bsub.add_parser("latency", help="glass to command: the simulated vehicle's camera through RTSP and "
                                          "RTP/SDP, and in process, with the time of each stage")
    lat.add_argument("--seconds", type=seconds(1.0, 600.0, above=False), default=20.0,
                     help="of engaged flight per path")
    lat.add_argument("--json", type=OutputFile(), help="write the figures here")
    lat.add_argument("--paths", nargs="+", choices=LATENCY_PATHS, default=list(LATENCY_PATHS),
                     help="rtsp: ArduPilot over MAVLink; sdp: the Bebop over ARSDK3; inproc: the simulated world in process")
    lat.add_argument("--policy", type=simple_name, default="a1", help="a folder name under policies/")
    add_force(lat, "--json")
    lat.set_defaults(handler=_latency)


def _latency(args) -> int:
    argv = ["--seconds", f"{args.seconds:g}", "--policy", args.policy, "--paths", *args.paths]
    return _run_bench("glass_latency", argv + (["--json", str(args.json)] if args.json is not None else []))


def _run_bench(name: str, argv: list[str]) -> int:
    """`python -m bench.NAME ARGV` in the checkout this package runs from: the benchmarks start the simulated
    vehicles and the daemon as tests/hil does, so they need the checkout, not only the installed package."""
    root = Path(__file__).resolve().parents[2]
    if not (root / "bench" / f"{name}.py").is_file():
        print(f"error: follower bench runs the benchmarks of a source checkout; there is no {root / 'bench'}",
              file=sys.stderr)
        return 2
    return subprocess.run([sys.executable, "-m", f"bench.{name}", *argv], cwd=root).returncode
