"""Frames per second of the simulated front camera (follower.sim.render.Renderer).

    python -m bench render_fps [--frames N] [--people K] [--supersample S] [--repeat R] [--processes P] [--json PATH]

Prints the settings and the measured rate. The people walk and turn, the camera moves and the lights
change so that every frame differs, as in data acquisition. With --repeat it prints every run and
the best and median (the machines are shared: the best run is the renderer's own speed, the median
what it gets beside others). With --processes P, P processes render at once and the total is shown.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from bench import positive, standalone  # noqa: E402
from follower.core.motion import RATE_HZ  # noqa: E402
from follower.sim.state import CameraState, Lighting, PersonLook, PersonState, Snapshot  # noqa: E402


def make_looks(n: int) -> list[PersonLook]:
    rng = np.random.default_rng(0)
    return [
        PersonLook(height=float(rng.uniform(1.6, 1.97)), width=float(rng.uniform(0.38, 0.5)),
                   skin=tuple(rng.uniform(0.3, 0.9, 3)), hair=tuple(rng.uniform(0.0, 0.6, 3)),
                   shirt=tuple(rng.uniform(0, 1, 3)), trousers=tuple(rng.uniform(0, 0.5, 3)),
                   headwear=("none", "cap", "headband")[i % 3])
        for i in range(n)
    ]


def snapshot(looks, i: int) -> Snapshot:
    t = i / RATE_HZ
    people = tuple(
        (look, PersonState(x=1.5 * math.cos(0.3 * t + k) + k, y=1.5 * math.sin(0.3 * t + k) - k,
                           body_yaw=math.pi + 0.5 * math.sin(t + k), head_yaw=math.pi + 0.8 * math.sin(1.3 * t + k)))
        for k, look in enumerate(looks)
    )
    cam = CameraState(x=-1.5 + 0.3 * math.sin(t), y=0.2 * math.cos(t), z=1.6, yaw=0.2 * math.sin(0.7 * t))
    light = Lighting(spot_on=(True, i % 300 < 150), spot_pos=((-3.0, -3.0 + math.sin(t), 2.5), (3.0, 3.0, 2.5)),
                     dark=(i % 600) >= 580)
    return Snapshot(camera=cam, people=people, lighting=light)


def run(args, settings_out=None) -> float:
    """Frames per second of one renderer over args.frames frames (after a warm-up)."""
    from follower.sim.render import Renderer

    looks = make_looks(args.people)
    renderer = Renderer(max_people=max(args.people, 1), supersample=args.supersample, seed=0)
    renderer.new_session(looks, np.random.default_rng(1))
    if settings_out is not None:
        q = renderer.model.vis.quality
        settings_out.append(
            f"renderer: output {renderer.width}x{renderer.height}, rendered at "
            f"{renderer.width * renderer.supersample}x{renderer.height * renderer.supersample} "
            f"(supersample {renderer.supersample}, INTER_AREA), people {args.people}, "
            f"MUJOCO_GL={os.environ['MUJOCO_GL']}, LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'default')}, "
            f"shadowsize={q.shadowsize}, numslices={q.numslices}, numstacks={q.numstacks}, numquads={q.numquads}, "
            f"offsamples={q.offsamples}, geoms={renderer.model.ngeom}, lights={renderer.model.nlight}, "
            f"cpus={os.cpu_count()}"
        )
    for i in range(30):  # warm-up: the first frames compile shaders and upload buffers
        renderer.render(snapshot(looks, i))
    snaps = [snapshot(looks, i) for i in range(args.frames)]
    t0 = time.perf_counter()
    for s in snaps:
        renderer.render(s)
    elapsed = time.perf_counter() - t0
    renderer.close()
    return args.frames / elapsed


def _worker(args, barrier, out):
    barrier.wait()
    out.put(run(args))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=positive(int), default=600)
    ap.add_argument("--people", type=positive(int, high=16), default=3, help="people in the scene (target + others)")
    ap.add_argument("--supersample", type=positive(int, high=8), default=2)
    ap.add_argument("--repeat", type=positive(int), default=3)
    ap.add_argument("--processes", type=positive(int, high=64), default=1)
    args = ap.parse_args(argv)

    rates = []
    for r in range(args.repeat):
        if args.processes == 1:
            settings: list[str] = []
            fps = run(args, settings if r == 0 else None)
            if settings:
                print(settings[0])
            print(f"run {r + 1}: {fps:.0f} frames/s ({1000 / fps:.2f} ms/frame)", flush=True)
        else:
            ctx = mp.get_context("spawn")
            barrier, out = ctx.Barrier(args.processes), ctx.Queue()
            procs = [ctx.Process(target=_worker, args=(args, barrier, out)) for _ in range(args.processes)]
            for p in procs:
                p.start()
            each = [out.get() for _ in procs]
            for p in procs:
                p.join()
            fps = sum(each)
            print(f"run {r + 1}: {args.processes} processes, {fps:.0f} frames/s in total "
                  f"({', '.join(f'{e:.0f}' for e in each)})", flush=True)
        rates.append(fps)
    print(f"best {max(rates):.0f} frames/s, median {float(np.median(rates)):.0f} frames/s "
          f"over {len(rates)} runs of {args.frames} frames, {args.processes} process(es); "
          f"load average {os.getloadavg()[0]:.1f}")
    return {"runs_fps": rates, "best_fps": max(rates), "median_fps": float(np.median(rates))}


if __name__ == "__main__":
    sys.exit(standalone(__file__))
