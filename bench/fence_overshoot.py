"""How far a double-integrator drone leaves the fence box under adversarial commands.

Compares the authors' braking law alone with the fence as built (braking law + stopping-distance
bound). Prints the worst excursion beyond the walls over random starts at rest.

    python -m bench fence_overshoot [--starts 1000] [--json PATH]
"""

import argparse
import math
import sys
import time

import numpy as np

from bench import positive, standalone
from follower.core.fence import Fence, braking_bounds, clamp
from follower.core.motion import CONTROL_PERIOD


def law_only(u, p, v, yaw, fence):
    """The authors' braking law with the a_max clip, without the stopping bound."""
    c, s = math.cos(yaw), math.sin(yaw)
    a = np.array([c * u[0] - s * u[1], s * u[0] + c * u[1]])
    for i, (lo, hi) in enumerate((fence.x, fence.y)):
        a_lo, a_hi = braking_bounds(p[i], v[i], lo, hi, fence)
        a[i] = min(max(a[i], a_lo), a_hi)
    a = np.clip(a, -fence.a_max, fence.a_max)
    return np.array([c * a[0] + s * a[1], -s * a[0] + c * a[1], 0.0, 0.0])


def worst_excursion(fn, starts, fence, seed=0, steps=300, dt=CONTROL_PERIOD):
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(starts):
        p = np.array([rng.uniform(*fence.x), rng.uniform(*fence.y), 1.2])
        v = np.zeros(2)
        yaw = rng.uniform(-math.pi, math.pi)
        for k in range(steps):
            if k % 60 == 0:
                heading = rng.uniform(-math.pi, math.pi)
            a = fn(np.array([5 * math.cos(heading), 5 * math.sin(heading), 0.0, 0.0]), p, v, yaw, fence)
            c, s = math.cos(yaw), math.sin(yaw)
            v += np.array([c * a[0] - s * a[1], s * a[0] + c * a[1]]) * dt
            p[:2] += v * dt
            worst = max(worst, p[0] - fence.x[1], fence.x[0] - p[0], p[1] - fence.y[1], fence.y[0] - p[1])
    return worst


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=positive(int), default=1000, help="random starts at rest")
    args = parser.parse_args(argv)
    fence = Fence()
    print(f"fence {fence.x} x {fence.y}, eta {fence.eta}, tau {fence.tau}, delay {fence.delay}, a_max {fence.a_max}")
    results = {}
    for name, fn in (("braking law only", law_only), ("fence (law + stopping bound)", clamp)):
        t0 = time.perf_counter()
        w = worst_excursion(fn, args.starts, fence)
        dt = time.perf_counter() - t0
        calls = args.starts * 300
        print(f"{name:30s} worst excursion {max(w, 0.0):.3f} m   ({1e6 * dt / calls:.1f} us per call)")
        results[name] = {"worst_excursion_m": max(w, 0.0), "per_call_us": 1e6 * dt / calls}
    return results


if __name__ == "__main__":
    sys.exit(standalone(__file__))
