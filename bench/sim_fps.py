"""Frames per second of synthetic acquisition (motion, rendering, artifacts, labels, HDF5 writing)
for 1 and 2 worker processes. Worker start-up (spawn, renderer compile, GL context) is included.

    .venv/bin/python -m bench.sim_fps [--users 4] [--minutes 0.5]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from follower.core.motion import CONTROL_PERIOD
from follower.sim.acquire import AcquireConfig, acquire, default_renderer, session_seed
from follower.sim.artifacts import Artifacts
from follower.sim.world import World


def stages(frames: int = 600) -> str:
    """Milliseconds per frame spent in the world (motion, drone, C_acq), the renderer and artifacts."""
    r = default_renderer()
    try:
        w = World(session_seed(0, 0))
        r.new_session(w.looks, np.random.default_rng(0))
        art = Artifacts(np.random.default_rng(0))
        t_world = t_render = t_art = 0.0
        for _ in range(frames):
            t0 = time.perf_counter()
            snap = w.snapshot()
            t1 = time.perf_counter()
            img = r.render(snap)
            t2 = time.perf_counter()
            art.apply(img)
            t3 = time.perf_counter()
            w.step(w.acq_control(CONTROL_PERIOD), CONTROL_PERIOD)
            t4 = time.perf_counter()
            t_world += (t1 - t0) + (t4 - t3)
            t_render += t2 - t1
            t_art += t3 - t2
    finally:
        r.close()
    k = 1000.0 / frames
    return f"per frame, one process: world {t_world * k:.2f} ms, render {t_render * k:.2f} ms, artifacts {t_art * k:.3f} ms"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--users", type=int, default=4)
    ap.add_argument("--minutes", type=float, default=0.5)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    config = AcquireConfig(users=args.users, minutes=args.minutes, seed=0)
    frames = config.users * config.frames
    print(f"{config.users} sessions x {config.frames} frames on {os.cpu_count()} CPUs (load {os.getloadavg()[0]:.1f})")
    print(stages())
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
