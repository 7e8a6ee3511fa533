"""Fuzz the daemon's console while it ticks on the wall clock: the long run of the test's fuzzer.

    python -m bench fuzz_console [--requests 100000] [--clients 64] [--rate-hz 30] [--seed 0] [--json PATH]

The daemon is the real Daemon, ConsoleServer and Services (run_daemon), with the minimal camera, link
and policy of follower.testing, which implement follower.core.io and follower.policy.base (a still
grey gradient, a vehicle hovering at the box centre that accepts commands, a policy that commands
zero): real objects, only cheap, so that the tick rate measured is the daemon's and not a renderer's.

A separate process sends generated requests over `--clients` REQ sockets at once: random bytes,
random JSON (deeply nested too), every command with mutated or random arguments, byte-level
mutations of valid requests, bracket bombs, invalid UTF-8 and surrogates, several frames, and a few
messages over the wire limit (which libzmq drops with the connection, by design: those are sent on
a throwaway socket and counted apart). It prints:

- inputs tried, and how many were answered;
- crashes: the daemon's run() raising or ending before the fuzzer is done (must be 0);
- hangs: requests without a reply within --hang-s (must be 0);
- replies that are not a JSON object with a boolean "ok" (must be 0);
- errors caught at the boundary (logged and counted; the tick went on);
- the tick rate during the fuzz: mean, and the worst period and p99 against the nominal 1/rate.

The console serves at most MAX_PER_POLL requests per tick, so 100,000 requests at 30 Hz take about
4 minutes. Exit status 1 if any crash, hang or malformed reply was seen. The fuzzer is
follower.testing.fuzz_console; tests/test_fuzz.py runs it for a few seconds under the slow marker,
this is the longer budget (issue 10).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

import numpy as np

from bench import positive, standalone
from follower.testing import fuzz_console

KIND = "fuzzer"


def main(argv: list[str] | None = None) -> tuple[dict, int]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=positive(int), default=100_000)
    parser.add_argument("--clients", type=positive(int, high=1024), default=64,
                        help="REQ sockets with a request outstanding at once")
    parser.add_argument("--rate-hz", type=positive(float, high=1000.0), default=30.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hang-s", type=positive(float, high=600), default=5.0,
                        help="no reply within this long counts as a hang")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.CRITICAL)  # the boundary logs what it catches; the counts are printed

    run = fuzz_console(args.requests, args.clients, args.rate_hz, args.seed, args.hang_s)
    result, crashes, times, daemon, services, link = run.result, run.crashes, run.times, run.daemon, run.services, run.link
    if not result:
        print(f"inputs tried: ?, crashes: {crashes}")
        return {"crashes_count": crashes}, 1
    t = np.array([x for x in times if result["t0"] <= x <= result["t1"]])
    period = np.diff(t) if len(t) > 1 else np.array([np.nan])
    nominal = 1.0 / args.rate_hz
    caught = dict(services.errors)
    console_errors = services.console.errors if services.console is not None else 0
    print(f"console fuzz, seed {args.seed}, {args.clients} clients, daemon at {args.rate_hz:g} Hz")
    print(f"inputs tried:        {result['tried']}  ({result['seconds']:.1f} s, {result['tried'] / result['seconds']:.0f}/s)")
    print(f"  by kind:           {json.dumps(dict(sorted(result['categories'].items())))}")
    print(f"  answered:          {result['answered']}  (+{result['dropped_by_design']} over the wire limit, dropped by libzmq by design)")
    print(f"crashes:             {crashes}")
    print(f"hangs:               {result['hangs']}  (no reply within {args.hang_s:g} s)")
    print(f"malformed replies:   {result['malformed']}")
    print(f"caught at boundary:  services {caught or 0}, console {console_errors}")
    print(f"ticks during fuzz:   {len(t)}  ->  {(len(t) - 1) / (t[-1] - t[0]):.2f} Hz mean (nominal {args.rate_hz:g})")
    print(f"tick period:         p50 {1000 * np.median(period):.2f} ms, p99 {1000 * np.percentile(period, 99):.2f} ms, "
          f"max {1000 * period.max():.2f} ms (nominal {1000 * nominal:.2f}); deadline misses {daemon.stats.deadline_misses}")
    print(f"vehicle:             {link.sent} commands sent, {link.hovers} hovers, {link.lands} lands; final state {daemon.supervisor.state.value}")
    bad = crashes or result["hangs"] or result["malformed"]
    figures = {
        "tried_count": result["tried"], "seconds_s": result["seconds"], "answered_count": result["answered"],
        "dropped_by_design_count": result["dropped_by_design"], "by_kind_count": dict(sorted(result["categories"].items())),
        "crashes_count": crashes, "hangs_count": result["hangs"], "malformed_count": result["malformed"],
        "caught_at_boundary_count": {"services": sum(caught.values()), "console": console_errors},
        "ticks_count": len(t), "tick_rate_hz": (len(t) - 1) / (t[-1] - t[0]),
        "tick_period_ms": {"p50": 1000 * float(np.median(period)), "p99": 1000 * float(np.percentile(period, 99)),
                           "max": 1000 * float(period.max()), "nominal": 1000 * nominal},
        "deadline_misses_count": daemon.stats.deadline_misses}
    return figures, 1 if bad else 0


if __name__ == "__main__":
    sys.exit(standalone(__file__))
