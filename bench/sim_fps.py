"""Frames per second of synthetic acquisition (motion, rendering, artifacts, labels, HDF5 writing)
for 1 and 2 worker processes. Worker start-up (spawn, renderer compile, GL context) is included.

    .venv/bin/python bench/sim_fps.py [--users 4] [--minutes 0.5]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from follower.sim.acquire import AcquireConfig, acquire


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--users", type=int, default=4)
    ap.add_argument("--minutes", type=float, default=0.5)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    config = AcquireConfig(users=args.users, minutes=args.minutes, seed=0)
    frames = config.users * config.frames
    print(f"{config.users} sessions x {config.frames} frames on {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory() as tmp:
        for w in args.workers:
            out = Path(tmp) / f"w{w}.h5"
            t0 = time.perf_counter()
            acquire(out, config, workers=w, show_progress=False)
            dt = time.perf_counter() - t0
            eta = 81_000 / (frames / dt) / 60.0
            print(f"workers={w}: {frames / dt:7.1f} frames/s  ({dt:5.1f} s; 81k frames would take {eta:4.1f} min)")


if __name__ == "__main__":
    main()
