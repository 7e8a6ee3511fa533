"""The tick rate while the flight log's disk is slow: through the outlet, and written on the tick.

    python -m bench flightlog_slow_disk [--seconds 10] [--delay-ms 200] [--policy a1] [--json PATH]

Three cases: a healthy disk, a slow disk through the outlet (what the daemon does), and, for contrast,
the same slow disk written on the tick (what it did before).

The daemon flies the simulated world at 30 Hz on the wall clock, engaged from 0.5 s. A slow disk is a
real file whose every write sleeps --delay-ms first. Prints per case: ticks, skipped slots (deadline
misses), the achieved tick rate, how late ticks started (p50, p99, max), and the outlet's counts.
"""

import argparse
import asyncio
import functools
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench import policy_folder, positive, simple_name, standalone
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
    return {"ticks_count": len(records), "deadline_misses_count": daemon.stats.deadline_misses,
            "rate_hz": len(records) / seconds, "late_p50_ms": float(np.percentile(late, 50)),
            "late_p99_ms": float(np.percentile(late, 99)), "late_max_ms": float(late.max()),
            "written_count": outlet["written"], "dropped_count": outlet["dropped"]}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=positive(float, high=600), default=10.0)
    parser.add_argument("--delay-ms", type=positive(float, high=10_000), default=200.0)
    parser.add_argument("--policy", type=simple_name, default="a1", help="a policy's name under --policies")
    parser.add_argument("--policies", type=Path, default=Path("policies"), help="the folder of the policies")
    args = parser.parse_args(argv)
    policy_folder(str(args.policies / args.policy))  # one line where it is not there
    config = parse_config({"policies": {"dir": str(args.policies), "load": [args.policy], "active": args.policy}})
    policies = load_policies(config)  # once, for the three flights
    cases = [("healthy disk, outlet", None, False), (f"{args.delay_ms:g} ms writes, outlet", args.delay_ms / 1000, False),
             (f"{args.delay_ms:g} ms writes, on the tick", args.delay_ms / 1000, True)]
    print(f"{args.seconds:g} s at 30 Hz on the wall clock, policy {args.policy}")
    print(f"{'case':>30} {'ticks':>6} {'misses':>7} {'rate Hz':>8} {'late p50':>9} {'p99':>7} {'max ms':>7} "
          f"{'written':>8} {'dropped':>8}")
    figures = {}
    with tempfile.TemporaryDirectory() as d:
        for i, (name, delay, inline) in enumerate(cases):
            r = figures[name] = fly(policies, config, args.seconds, delay, inline, Path(d) / f"{i}.mcap")
            print(f"{name:>30} {r['ticks_count']:6d} {r['deadline_misses_count']:7d} {r['rate_hz']:8.1f} "
                  f"{r['late_p50_ms']:9.2f} {r['late_p99_ms']:7.2f} {r['late_max_ms']:7.1f} {r['written_count']:8d} "
                  f"{r['dropped_count']:8d}")
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
