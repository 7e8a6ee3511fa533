"""Fuzz the daemon's console against a live Daemon tick on the wall clock (issue 10; not in `make test`).

    .venv/bin/python -m bench.fuzz_console [--requests 100000] [--clients 32] [--rate-hz 30] [--seed 0]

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
4 minutes. Exit status 1 if any crash, hang or malformed reply was seen.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import multiprocessing as mp
import random
import sys
import time

import numpy as np

from follower.daemon.console import MAX_WIRE
from follower.testing import build_daemon, generate


# -- the fuzzing client (a separate process) --------------------------------------------------------


def fuzz_client(endpoint: str, n: int, clients: int, seed: int, hang_s: float, out) -> None:
    import zmq

    rng = random.Random(seed)
    ctx = zmq.Context()
    socks = []
    for _ in range(clients):
        s = ctx.socket(zmq.REQ)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(endpoint)
        socks.append(s)
    poller = zmq.Poller()
    for s in socks:
        poller.register(s, zmq.POLLIN)
    sent_at: dict = {}
    result = {"tried": 0, "answered": 0, "hangs": 0, "malformed": 0, "dropped_by_design": 0, "categories": {}}

    def send(sock) -> None:
        category, frames = generate(rng)
        result["tried"] += 1
        result["categories"][category] = result["categories"].get(category, 0) + 1
        sock.send_multipart(frames)
        sent_at[sock] = (time.monotonic(), frames)

    for s in socks:
        if result["tried"] < n:
            send(s)
    # Every 1,000 inputs, one over the wire limit on a throwaway socket: libzmq drops it and the
    # connection (ZMQ_MAXMSGSIZE), by design, so no reply is expected; the server must live on.
    next_oversize = 1000
    while sent_at:
        ready = dict(poller.poll(200))
        now = time.monotonic()
        for s in list(sent_at):
            if s in ready:
                raw = s.recv()
                result["answered"] += 1
                try:
                    reply = json.loads(raw)
                    if not (isinstance(reply, dict) and isinstance(reply.get("ok"), bool)):
                        raise ValueError(reply)
                except ValueError:
                    result["malformed"] += 1
                    if result["malformed"] <= 5:
                        print(f"malformed reply {raw[:200]!r} to {sent_at[s][1]!r:.200}", file=sys.stderr)
                del sent_at[s]
                if result["tried"] < n:
                    send(s)
            elif now - sent_at[s][0] > hang_s:
                result["hangs"] += 1
                print(f"no reply within {hang_s} s to {sent_at[s][1]!r:.200}", file=sys.stderr)
                poller.unregister(s)
                s.close(linger=0)
                del sent_at[s]
                fresh = ctx.socket(zmq.REQ)
                fresh.setsockopt(zmq.LINGER, 0)
                fresh.connect(endpoint)
                poller.register(fresh, zmq.POLLIN)
                if result["tried"] < n:
                    send(fresh)
        if result["tried"] >= next_oversize and result["tried"] < n:
            next_oversize += 1000
            big = ctx.socket(zmq.REQ)
            big.setsockopt(zmq.LINGER, 0)
            big.connect(endpoint)
            big.send(b"[" * (MAX_WIRE + 1))
            big.close(linger=0)
            result["tried"] += 1
            result["dropped_by_design"] += 1
    for s in list(poller.sockets):
        s[0].close(linger=0)
    ctx.term()
    out.put(result)


# -- the run --------------------------------------------------------------------------------------


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=100_000)
    parser.add_argument("--clients", type=int, default=64, help="REQ sockets with a request outstanding at once")
    parser.add_argument("--rate-hz", type=float, default=30.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hang-s", type=float, default=5.0, help="no reply within this long counts as a hang")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.CRITICAL)  # the boundary logs what it catches; the counts are printed

    from follower.daemon.app import Services, run_daemon
    from follower.daemon.console import ConsoleServer

    times: list[float] = []
    daemon, config, camera, link = build_daemon(args.rate_hz, on_tick=lambda r: times.append(r.time))
    services = Services(daemon, None)
    crashes = 0
    result: dict = {}

    async def fly():
        nonlocal result
        console = ConsoleServer(config.console, services.handle)
        spawn = mp.get_context("spawn")
        queue = spawn.Queue()
        proc = spawn.Process(target=fuzz_client,
                             args=(console.command_endpoint, args.requests, args.clients, args.seed, args.hang_s, queue))
        run = asyncio.ensure_future(run_daemon(daemon, config, console=console, services=services, handle_signals=False))
        await asyncio.sleep(0.5)
        daemon.request("engage")  # fly while fuzzed: the policy runs, the fence clamps, the link sends
        t0 = time.monotonic()
        proc.start()
        try:
            while proc.is_alive() and queue.empty() and not run.done():
                await asyncio.sleep(0.25)
            if run.done():
                raise RuntimeError(f"the daemon's run() ended while the fuzzer was still running: {run.result()!r}")
            result = await asyncio.get_running_loop().run_in_executor(None, queue.get, True, 30)
            result["t0"], result["t1"] = t0, time.monotonic()
            result["seconds"] = result["t1"] - t0
            daemon.stop()
            await run
        finally:
            proc.join(5)
            if proc.is_alive():
                proc.terminate()
            console.close()

    try:
        asyncio.run(fly())
    except Exception as exc:  # noqa: BLE001 - a crash is what we are counting
        crashes += 1
        print(f"CRASH: {type(exc).__name__}: {exc}", file=sys.stderr)

    if not result:
        print(f"inputs tried: ?, crashes: {crashes}")
        return 1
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
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
