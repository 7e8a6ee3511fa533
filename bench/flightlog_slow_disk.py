"""The tick rate while the flight log's disk is slow: healthy disk, slow disk through the outlet (what
the daemon does), and, for contrast, the same slow disk written on the tick (what it did before).

    .venv/bin/python -m bench.flightlog_slow_disk [--seconds 10] [--delay-ms 200] [--policy a1]

The daemon flies the simulated world at 30 Hz on the wall clock, engaged from 0.5 s. A slow disk is a
real file whose every write sleeps --delay-ms first. Prints per case: ticks, skipped slots (deadline
misses), the achieved tick rate, how late ticks started (p50, p99, max), and the outlet's counts.
"""

import argparse
import asyncio
import functools
import tempfile
from pathlib import Path

import numpy as np

from follower.compose import build, load_policies
from follower.config import parse_config
from follower.daemon import runtime
from follower.daemon.clock import MonotonicClock
from follower.daemon.flightlog import FlightLog
from follower.daemon.outlet import Outlet

from tests.test_hardening_flightlog import SlowFile  # (the tests' slow disk, the same one)


class OnTheTick(Outlet):
    """Writes in put(), on the tick's own thread: the old behaviour, for contrast only."""

    def put(self, messages, log_time_ns):
        self.sink.write(messages, log_time_ns)
        self.written += len(messages)
        return True


def fly(policies, config, seconds: float, delay: float | None, inline: bool, out: Path) -> dict:
    opener = None if delay is None else functools.partial(SlowFile, delay=delay)
    log = FlightLog(out, open_stream=opener)
    runtime.Outlet = OnTheTick if inline else Outlet
    records = []
    try:  # the simulated world of seed 0
        daemon = build(config, MonotonicClock(), policies=policies, flight_log=log, on_tick=records.append).daemon
    finally:
        runtime.Outlet = Outlet

    asyncio.run(daemon.fly(seconds))
    late = np.array([r.late_ms for r in records])
    outlet = daemon.outlets["flight log"].status()
    return {"ticks": len(records), "misses": daemon.stats.deadline_misses, "rate": len(records) / seconds,
            "late_p50": np.percentile(late, 50), "late_p99": np.percentile(late, 99), "late_max": late.max(),
            "written": outlet["written"], "dropped": outlet["dropped"]}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--delay-ms", type=float, default=200.0)
    parser.add_argument("--policy", default="a1")
    parser.add_argument("--policies", default="policies")
    args = parser.parse_args()
    config = parse_config({"policies": {"dir": args.policies, "load": [args.policy], "active": args.policy}})
    policies = load_policies(config)  # once, for the three flights
    cases = [("healthy disk, outlet", None, False), (f"{args.delay_ms:g} ms writes, outlet", args.delay_ms / 1000, False),
             (f"{args.delay_ms:g} ms writes, on the tick", args.delay_ms / 1000, True)]
    print(f"{args.seconds:g} s at 30 Hz on the wall clock, policy {args.policy}")
    print(f"{'case':>30} {'ticks':>6} {'misses':>7} {'rate Hz':>8} {'late p50':>9} {'p99':>7} {'max ms':>7} "
          f"{'written':>8} {'dropped':>8}")
    with tempfile.TemporaryDirectory() as d:
        for i, (name, delay, inline) in enumerate(cases):
            r = fly(policies, config, args.seconds, delay, inline, Path(d) / f"{i}.mcap")
            print(f"{name:>30} {r['ticks']:6d} {r['misses']:7d} {r['rate']:8.1f} {r['late_p50']:9.2f} "
                  f"{r['late_p99']:7.2f} {r['late_max']:7.1f} {r['written']:8d} {r['dropped']:8d}")


if __name__ == "__main__":
    main()
