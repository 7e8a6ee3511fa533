"""A user out of view: what M1 says when the head is beside or outside the camera's view, and whether
each approach turns back to the user from there.

    nice .venv/bin/python -m bench.lost_user --policies policies/a1 policies/a2 policies/a3 [--seconds 15] [--look-seed 0]

A still user (the closed-loop experiments' StillUser, look drawn by `--look-seed`; 0 is the HIL
vehicles' user) and the drone 1.5 m in front of them at head height, turned away by a yaw offset:
the head is then at bearing -offset in the drone's frame (negative: to its right), outside the 80
degree view beyond 40 degrees.

1. For each policy with a pose estimate (A1, A3): M1's estimated range and bearing against the true
   ones, for offsets -90 to 90 degrees, from one rendered frame each.
2. For each policy and controller C on the true pose: a closed-loop flight of `--seconds` from each
   offset of `--offsets`, and where it ends: the distance error (|horizontal range - 1.5 m|) and the
   azimuth of the head in the drone's frame (0: facing it). "found" when both are small (0.3 m, 15 deg).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from follower.experiments.closed_loop import approach_start, fly
from follower.sim.vehicles.world import StillUser

FOUND_M, FOUND_DEG = 0.3, 15.0


def estimates(policy_dir: str, renderer, user, look, offsets) -> list[str]:
    from follower.policy.registry import load_policy
    from follower.sim.flight import SimFlight

    policy = load_policy(policy_dir)
    rows = []
    for off in offsets:
        x, y, z, yaw = approach_start(user, 0.0)
        flight = SimFlight(renderer, look, user=user, seed=0, start=(x, y, z, yaw + math.radians(off)))
        flight.advance_to(0.2)
        _, image = flight.render_delayed()
        tx, ty, _, _ = flight.truth()
        out = policy.step(image, np.zeros(2, np.float32))
        px, py = float(out.pose[0]), float(out.pose[1])
        rows.append(f"| {off:+d} | {math.degrees(math.atan2(ty, tx)):+.0f} | {math.hypot(tx, ty):.2f} | "
                    f"{math.degrees(math.atan2(py, px)):+.0f} | {math.hypot(px, py):.2f} | {out.control[3]:+.2f} |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", nargs="+", required=True)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--look-seed", type=int, default=0)
    parser.add_argument("--offsets", nargs="+", type=int, default=[-90, -60, -45, 0, 45, 60, 90, 180])
    args = parser.parse_args()

    from follower.policy.manifest import load_manifest
    from follower.sim.person import sample_look
    from follower.sim.render import Renderer

    renderer, user = Renderer(), StillUser()
    look = sample_look(np.random.default_rng(args.look_seed), headwear="none")
    for p in args.policies:
        if load_manifest(p).approach in ("A1", "A3"):
            print(f"\n{p}: M1's estimate from one frame (bearing > 0: the head to the drone's left)\n")
            print("| yaw offset (deg) | true bearing | true range (m) | M1 bearing | M1 range (m) | wz (rad/s) |")
            print("| --- | --- | --- | --- | --- | --- |")
            print("\n".join(estimates(p, renderer, user, look, range(-90, 91, 15))), flush=True)

    names = [*args.policies, "C (true pose)"]
    print(f"\nClosed loop, {args.seconds:g} s from each yaw offset: distance error (m) / head azimuth (deg) at the "
          f"end, * = found (< {FOUND_M} m and < {FOUND_DEG:g} deg)\n")
    print("| yaw offset (deg) | " + " | ".join(names) + " |")
    print("| --- |" + " --- |" * len(names))
    found = dict.fromkeys(names, 0)
    for off in args.offsets:
        cells = []
        for name in names:
            x, y, z, yaw = approach_start(user, 0.0)
            track = fly(None if name.startswith("C ") else name, 0, args.seconds, renderer, user=user,
                        start=(x, y, z, yaw + math.radians(off)), look_seed=args.look_seed)
            d, az, _ = track.errors[-1]
            ok = d < FOUND_M and math.degrees(az) < FOUND_DEG
            found[name] += ok
            cells.append(f"{d:.2f} / {math.degrees(az):.0f}{' *' if ok else ''}")
        print(f"| {off:+d} | " + " | ".join(cells) + " |", flush=True)
    print("\nfound: " + ", ".join(f"{n} {k}/{len(args.offsets)}" for n, k in found.items()))


if __name__ == "__main__":
    main()
