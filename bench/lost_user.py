"""A user out of view: what M1 says about a head beside or outside the view, and who turns back to it.

    nice python -m bench lost_user --policies policies/a1 policies/a2 policies/a3 [--seconds 15] [--look-seed 0] [--json PATH]

A diagnostic (docs/learning.md cites its figures): whether each approach turns back to the user.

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
import sys

import numpy as np

from bench import policy_folder, positive, standalone
from follower.experiments.closed_loop import approach_start, fly
from follower.sim.vehicles.world import StillUser

FOUND_M, FOUND_DEG = 0.3, 15.0
KIND = "diagnostic"


def estimates(policy_dir: str, renderer, user, look, offsets) -> tuple[list[str], dict]:
    from follower.policy.registry import load_policy
    from follower.sim.flight import SimFlight

    policy = load_policy(policy_dir)
    rows, figures = [], {}
    for off in offsets:
        x, y, z, yaw = approach_start(user, 0.0)
        flight = SimFlight(renderer, look, user=user, seed=0, start=(x, y, z, yaw + math.radians(off)))
        flight.advance_to(0.2)
        _, image = flight.render_delayed()
        tx, ty, _, _ = flight.truth()
        out = policy.step(image, np.zeros(2, np.float32))
        px, py = float(out.pose[0]), float(out.pose[1])
        figures[f"{off:+d}"] = {"true_bearing_deg": math.degrees(math.atan2(ty, tx)), "true_range_m": math.hypot(tx, ty),
                                "m1_bearing_deg": math.degrees(math.atan2(py, px)), "m1_range_m": math.hypot(px, py),
                                "wz_rad_per_s": float(out.control[3])}
        rows.append(f"| {off:+d} | {math.degrees(math.atan2(ty, tx)):+.0f} | {math.hypot(tx, ty):.2f} | "
                    f"{math.degrees(math.atan2(py, px)):+.0f} | {math.hypot(px, py):.2f} | {out.control[3]:+.2f} |")
    return rows, figures


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", nargs="+", type=policy_folder, required=True)
    parser.add_argument("--seconds", type=positive(float, high=600.0), default=15.0)
    parser.add_argument("--look-seed", type=int, default=0)
    parser.add_argument("--offsets", nargs="+", type=int, default=[-90, -60, -45, 0, 45, 60, 90, 180])
    args = parser.parse_args(argv)
    args.policies = [str(p) for p in args.policies]
    figures: dict = {"m1_estimate_by_yaw_offset": {}, "closed_loop_by_yaw_offset": {}}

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
            rows, figures["m1_estimate_by_yaw_offset"][p] = estimates(p, renderer, user, look, range(-90, 91, 15))
            print("\n".join(rows), flush=True)

    names = [*args.policies, "C (true pose)"]
    print(f"\nClosed loop, {args.seconds:g} s from each yaw offset: distance error (m) / head azimuth (deg) at the "
          f"end, * = found (< {FOUND_M} m and < {FOUND_DEG:g} deg)\n")
    print("| yaw offset (deg) | " + " | ".join(names) + " |")
    print("| --- |" + " --- |" * len(names))
    found = dict.fromkeys(names, 0)
    for off in args.offsets:
        cells, flights = [], figures["closed_loop_by_yaw_offset"].setdefault(f"{off:+d}", {})
        for name in names:
            x, y, z, yaw = approach_start(user, 0.0)
            track = fly(None if name.startswith("C ") else name, 0, args.seconds, renderer, user=user,
                        start=(x, y, z, yaw + math.radians(off)), look_seed=args.look_seed)
            d, az, _ = track.errors[-1]
            ok = d < FOUND_M and math.degrees(az) < FOUND_DEG
            found[name] += ok
            flights[name] = {"distance_error_m": float(d), "head_azimuth_deg": math.degrees(az), "found": bool(ok)}
            cells.append(f"{d:.2f} / {math.degrees(az):.0f}{' *' if ok else ''}")
        print(f"| {off:+d} | " + " | ".join(cells) + " |", flush=True)
    print("\nfound: " + ", ".join(f"{n} {k}/{len(args.offsets)}" for n, k in found.items()))
    figures["found_count"] = found
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
