"""Frames per second of synthetic acquisition (follower sim acquire), by worker processes.

    python -m bench sim_fps [--users 4] [--minutes 0.5] [--workers 1 2] [--json PATH]

Motion, rendering, artifacts, labels and HDF5 writing, for 1 and 2 worker processes, worker start-up
(spawn, renderer compile, GL context) included; and the time per frame of each stage in one process.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import positive, standalone
from follower.core.motion import CONTROL_PERIOD
from follower.sim.acquire import AcquireConfig, acquire, default_renderer, session_seed
from follower.sim.artifacts import Artifacts
from follower.sim.world import World


def stages(frames: int = 600) -> dict:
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
    return {"world_ms": t_world * k, "render_ms": t_render * k, "artifacts_ms": t_art * k}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--users", type=positive(int), default=4)
    ap.add_argument("--minutes", type=positive(float), default=0.5)
    ap.add_argument("--workers", type=positive(int, high=64), nargs="+", default=[1, 2])
    args = ap.parse_args(argv)
    config = AcquireConfig(users=args.users, minutes=args.minutes, seed=0)
    frames = config.users * config.frames
    print(f"{config.users} sessions x {config.frames} frames on {os.cpu_count()} CPUs (load {os.getloadavg()[0]:.1f})")
    per_frame = stages()
    print(f"per frame, one process: world {per_frame['world_ms']:.2f} ms, render {per_frame['render_ms']:.2f} ms, "
          f"artifacts {per_frame['artifacts_ms']:.3f} ms")
    figures = {"frames_count": frames, "per_frame_one_process": per_frame, "by_workers": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for w in args.workers:
            out = Path(tmp) / f"w{w}.h5"
            t0 = time.perf_counter()
            acquire(out, config, workers=w, show_progress=False)
            dt = time.perf_counter() - t0
            eta = 81_000 / (frames / dt) / 60.0
            figures["by_workers"][str(w)] = {"rate_fps": frames / dt, "seconds_s": dt, "81k_frames_min": eta}
            print(f"workers={w}: {frames / dt:7.1f} frames/s  ({dt:5.1f} s; 81k frames would take {eta:4.1f} min)")
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
