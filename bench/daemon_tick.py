"""The daemon at 30 Hz on the wall clock, flying the simulated world: tick jitter, latency, CPU.

    .venv/bin/python bench/daemon_tick.py [--policy a1] [--seconds 20] [--policies policies]

Prints, for the engaged part of the flight:
- tick period jitter: |actual period - 1/30 s|, p50 and p99 (absolute deadlines: no drift);
- frame-to-command latency: camera capture time to command sent, p50 and p99 (includes the simulated
  60 ms camera pipeline latency; the daemon's own part is printed separately as tick-to-command);
- the daemon process's CPU use in % of one core, which includes rendering the simulated camera.
"""

import argparse
import asyncio
import resource
import time

import numpy as np

from follower.config import parse_config
from follower.daemon.clock import MonotonicClock
from follower.daemon.runtime import Daemon
from follower.policy.registry import load_policies
from follower.sim.devices import simulated_world


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="a1")
    parser.add_argument("--policies", default="policies")
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()

    policies = load_policies(args.policies, [args.policy])
    config = parse_config({"policies": {"dir": args.policies, "load": [args.policy], "active": args.policy}})
    clock = MonotonicClock()
    _, camera, link = simulated_world(0, clock)
    records = []
    daemon = Daemon(config, camera, link, policies, clock, on_tick=records.append)

    async def fly():
        async def operator():
            await asyncio.sleep(0.5)
            daemon.request("engage")

        task = asyncio.ensure_future(operator())
        await daemon.run(duration=args.seconds)
        await task

    cpu0, wall0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    asyncio.run(fly())
    cpu1, wall1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    cpu = (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime)

    engaged = [r for r in records if r.state == "engaged"]
    t = np.array([r.time for r in records])
    jitter = np.abs(np.diff(t) - daemon.period) * 1000
    latency = np.array([(r.sent_time - r.frame_time) * 1000 for r in engaged])
    own = np.array([(r.sent_time - r.time) * 1000 for r in engaged])
    inference = np.array([r.inference_ms for r in engaged if r.inference_ms is not None])
    pct = lambda a, q: float(np.percentile(a, q)) if len(a) else float("nan")  # noqa: E731
    print(f"policy {args.policy}, {len(records)} ticks in {wall1 - wall0:.1f} s ({len(engaged)} engaged), "
          f"deadline misses {daemon.stats.deadline_misses}, late inferences {daemon.stats.late_inferences}")
    print(f"tick period jitter      p50 {pct(jitter, 50):6.2f} ms   p99 {pct(jitter, 99):6.2f} ms")
    print(f"frame-to-command        p50 {pct(latency, 50):6.2f} ms   p99 {pct(latency, 99):6.2f} ms   (capture to sent)")
    print(f"tick-to-command         p50 {pct(own, 50):6.2f} ms   p99 {pct(own, 99):6.2f} ms   (the daemon's own part)")
    print(f"inference               p50 {pct(inference, 50):6.2f} ms   p99 {pct(inference, 99):6.2f} ms")
    print(f"CPU                     {100 * cpu / (wall1 - wall0):.0f}% of one core (includes rendering the simulated camera)")


if __name__ == "__main__":
    main()
