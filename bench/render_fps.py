"""Frames per second of the simulated front camera (follower.sim.render.Renderer), one process.

Usage: python bench/render_fps.py [--frames N] [--people K] [--supersample S]
Prints the settings and the measured rate; the people walk and the camera turns so that every frame
differs (moving lights included), as in data acquisition.
"""

from __future__ import annotations

import argparse
import math
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from follower.sim.render import Renderer  # noqa: E402
from follower.sim.state import CameraState, Lighting, PersonLook, PersonState, Snapshot  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--people", type=int, default=3, help="people in the scene (target + others)")
    ap.add_argument("--supersample", type=int, default=2)
    args = ap.parse_args()

    rng = np.random.default_rng(0)
    looks = [
        PersonLook(height=float(rng.uniform(1.6, 1.97)), width=float(rng.uniform(0.38, 0.5)),
                   skin=tuple(rng.uniform(0.3, 0.9, 3)), hair=tuple(rng.uniform(0.0, 0.6, 3)),
                   shirt=tuple(rng.uniform(0, 1, 3)), trousers=tuple(rng.uniform(0, 0.5, 3)),
                   headwear=("none", "cap", "headband")[i % 3])
        for i in range(args.people)
    ]
    renderer = Renderer(max_people=max(args.people, 1), supersample=args.supersample, seed=0)
    renderer.new_session(looks, rng)
    print(f"renderer: output {renderer.width}x{renderer.height}, rendered at "
          f"{renderer.width * renderer.supersample}x{renderer.height * renderer.supersample} "
          f"(supersample {renderer.supersample}), people {args.people}, MUJOCO_GL={os.environ['MUJOCO_GL']}, "
          f"shadowsize={renderer.model.vis.quality.shadowsize}, numslices={renderer.model.vis.quality.numslices}, "
          f"numstacks={renderer.model.vis.quality.numstacks}, offsamples={renderer.model.vis.quality.offsamples}, "
          f"geoms={renderer.model.ngeom}, lights={renderer.model.nlight}")

    def snapshot(i: int) -> Snapshot:
        t = i / 30.0
        people = tuple(
            (look, PersonState(x=1.5 * math.cos(0.3 * t + k), y=1.5 * math.sin(0.3 * t + k) + k,
                               body_yaw=math.pi + 0.5 * math.sin(t + k), head_yaw=math.pi + 0.8 * math.sin(1.3 * t + k)))
            for k, look in enumerate(looks)
        )
        cam = CameraState(x=-1.5 + 0.3 * math.sin(t), y=0.2 * math.cos(t), z=1.6, yaw=0.2 * math.sin(0.7 * t))
        light = Lighting(spot_on=(True, i % 300 < 150), spot_pos=((-3.0, -3.0 + math.sin(t), 2.5), (3.0, 3.0, 2.5)),
                         dark=(i % 600) >= 580)
        return Snapshot(camera=cam, people=people, lighting=light)

    for i in range(30):  # warm-up: first frames compile shaders and upload buffers
        renderer.render(snapshot(i))
    snaps = [snapshot(i) for i in range(args.frames)]
    t0 = time.perf_counter()
    for s in snaps:
        renderer.render(s)
    elapsed = time.perf_counter() - t0
    print(f"{args.frames} frames in {elapsed:.2f} s: {args.frames / elapsed:.0f} frames/s "
          f"({1000 * elapsed / args.frames:.2f} ms/frame)")
    renderer.close()


if __name__ == "__main__":
    main()
