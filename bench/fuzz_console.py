"""Fuzz the daemon's console against a live Daemon tick on the wall clock (issue 10; not in `make test`).

    .venv/bin/python bench/fuzz_console.py [--requests 100000] [--clients 32] [--rate-hz 30] [--seed 0]

The daemon is the real Daemon, ConsoleServer and Services (run_daemon), with a minimal camera, link
and policy that implement follower.core.io and follower.policy.base (a still grey gradient, a vehicle
hovering at the box centre that accepts commands, a policy that commands zero): real objects, only
cheap, so that the tick rate measured is the daemon's and not a renderer's.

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
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from follower.config import ControllerParams, parse_config  # noqa: E402
from follower.core.io import VEHICLE_ACTIONS, Connection, Frame, LinkHealth, OdometrySample, VideoHealth  # noqa: E402
from follower.core.types import IMAGE_SHAPE, Odometry  # noqa: E402
from follower.daemon.console import COMMANDS, MAX_REQUEST, MAX_WIRE  # noqa: E402
from follower.policy.base import Outputs, Policy  # noqa: E402


# -- a minimal world: real implementations of the I/O contracts, without a simulator ----------------


class StillCamera:
    """A FrameSource whose newest frame is always a fresh, still grey gradient (a uniform frame would
    be judged corrupt, as a decoder's grey fill is)."""

    def __init__(self, clock):
        self.clock = clock
        self.image = np.broadcast_to(np.linspace(64, 192, IMAGE_SHAPE[1], dtype=np.uint8)[None, :, None], IMAGE_SHAPE).copy()
        self.seq = 0
        self._closed = asyncio.Event()

    async def run(self) -> None:
        await self._closed.wait()

    def latest(self) -> Frame:
        self.seq += 1
        return Frame(self.image, self.clock.now(), self.seq)

    def health(self, now: float) -> VideoHealth:
        return VideoHealth(Connection.CONNECTED, now, self.seq)

    def close(self) -> None:
        self._closed.set()


class HoveringLink:
    """A Link to a vehicle hovering at (0, 0, 1.2) that accepts commands; it counts what it is sent."""

    def __init__(self, clock):
        self.clock = clock
        self.sent = self.hovers = self.lands = 0
        self._closed = asyncio.Event()

    async def run(self) -> None:
        await self._closed.wait()

    def latest(self) -> OdometrySample:
        odo = Odometry(0.0, 0.0, yaw=0.0, position=(0.0, 0.0, 1.2), velocity_world=(0.0, 0.0, 0.0))
        return OdometrySample(odo, self.clock.now())

    def health(self, now: float) -> LinkHealth:
        return LinkHealth(Connection.CONNECTED, now, accepts_commands=True, mode="GUIDED_NOGPS", armed=True, airborne=True)

    def send(self, command, now: float) -> None:
        self.sent += 1

    def hover(self, now: float) -> None:
        self.hovers += 1

    def land(self, now: float) -> None:
        self.lands += 1

    def vehicle(self, action: str, now: float) -> tuple[bool, str]:
        return action != "emergency", f"{action}: done" if action != "emergency" else "emergency: refused here"

    def close(self) -> None:
        self._closed.set()


class StillPolicy(Policy):
    """Commands zero; keeps the controller parameters it is given (as an A1 policy does)."""

    approach = "still"
    roles = ()

    def __init__(self, name: str = "still"):
        super().__init__(name, Path("."), None, {})
        self._controller = ControllerParams().model_dump()

    def controller_params(self) -> dict:
        return dict(self._controller)

    def configure_controller(self, params: dict) -> None:
        self._controller = dict(params)

    def infer(self, images, odom) -> Outputs:
        return Outputs(np.zeros((len(images), 4)), None)


def build_daemon(rate_hz: float = 30.0, on_tick=None):
    """(daemon, config, camera, link): a Daemon on the wall clock with the minimal world above."""
    from follower.daemon.clock import MonotonicClock
    from follower.daemon.runtime import Daemon

    config = parse_config({
        "daemon": {"rate_hz": rate_hz},
        "policies": {"load": ["still", "other"], "active": "still"},
        "console": {"command": "tcp://127.0.0.1:*", "status": "tcp://127.0.0.1:*", "unauthenticated_loopback": True},
    })
    clock = MonotonicClock()
    camera, link = StillCamera(clock), HoveringLink(clock)
    policies = {"still": StillPolicy("still"), "other": StillPolicy("other")}
    return Daemon(config, camera, link, policies, clock, on_tick=on_tick), config, camera, link


# -- request generation ----------------------------------------------------------------------------

_WEIRD_STRINGS = ["", "a" * 300, "\ud800", "\x00", "é", "controller.distance", "controller.", "../../etc", "*", "a1",
                  "still", "other", "💥", "\\", '"', "NaN", "1e400", "true", "{}", "[]"]
_WEIRD_NUMBERS = [0, -1, 1, 2**31, 2**63, -(2**63), 10**300, 0.5, 1.5, 3.0, 1e-300, 1e300, -0.0, 9.99, 10.0, 10.000001]


def _json_value(rng: random.Random, depth: int):
    r = rng.random()
    if depth <= 0 or r < 0.35:
        return rng.choice([None, True, False, rng.choice(_WEIRD_NUMBERS), rng.uniform(-1e6, 1e6), rng.choice(_WEIRD_STRINGS),
                           rng.randint(-10**6, 10**6)])
    if r < 0.7:
        return [_json_value(rng, depth - 1) for _ in range(rng.randint(0, 4))]
    return {rng.choice(["cmd", "param", "value", "policy", "action", "x", ""] + _WEIRD_STRINGS[:5]): _json_value(rng, depth - 1)
            for _ in range(rng.randint(0, 4))}


_ascii = random.Random(1)


def _dump(obj) -> bytes:
    # Half with raw UTF-8 (a lone surrogate then becomes invalid UTF-8 on the wire), half \u-escaped.
    return json.dumps(obj, ensure_ascii=_ascii.random() < 0.5).encode("utf-8", "surrogatepass")


def _command(rng: random.Random) -> dict:
    cmd = rng.choice(COMMANDS)
    req: dict = {"cmd": cmd}
    if cmd == "use":
        req["policy"] = rng.choice(["still", "other", "nope", *_WEIRD_STRINGS])
    elif cmd == "vehicle":
        req["action"] = rng.choice([*VEHICLE_ACTIONS, "fly", 1, None])
    elif cmd == "set":
        req["param"] = rng.choice([f"controller.{k}" for k in ControllerParams.model_fields] + ["fence.margin", "controller", "x"])
        req["value"] = rng.choice([rng.uniform(-20, 20), rng.choice(_WEIRD_NUMBERS), rng.choice(_WEIRD_STRINGS), True, None, [1]])
    if rng.random() < 0.2:  # an extra or a wrong argument
        req[rng.choice(["extra", "cmd", "value", "policy"])] = _json_value(rng, 2)
    return req


def _mutate(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 6)):
        op = rng.random()
        pos = rng.randint(0, len(b)) if b else 0
        if op < 0.4 and b:
            b[min(pos, len(b) - 1)] = rng.randrange(256)
        elif op < 0.7:
            b[pos:pos] = bytes([rng.randrange(256)])
        elif b:
            del b[min(pos, len(b) - 1)]
    return bytes(b)


def generate(rng: random.Random) -> tuple[str, list[bytes]]:
    """(category, frames) of one generated request."""
    r = rng.random()
    if r < 0.25:
        return "command", [_dump(_command(rng))]
    if r < 0.40:
        return "json", [_dump(_json_value(rng, rng.randint(1, 12)))]
    if r < 0.55:
        return "mutated", [_mutate(rng, _dump(_command(rng)))]
    if r < 0.67:
        return "bytes", [rng.randbytes(rng.choice([0, 1, 2, 8, 64, 512, 4096, 4097, 6000]))]
    if r < 0.79:  # bracket bombs: deep nesting near and over the size limit
        n = rng.choice([9, 50, 500, 1000, 2047, 2048, 4000, 4096, 5000])
        opener, closer = rng.choice([(b"[", b"]"), (b'{"a":', b"}"), (b'{"cmd":"set","value":[', b"]}")])
        body = opener * n + (closer * n if rng.random() < 0.5 else b"")
        # Over MAX_WIRE libzmq drops the message with the connection (sent apart, below); up to it, the server answers.
        return "nested", [body[: rng.choice([MAX_REQUEST, MAX_REQUEST - 1, min(len(body), MAX_WIRE)])]]
    if r < 0.86:
        text = rng.choice(['{"cmd": "set", "param": "controller.distance", "value": %s}', '{"cmd": %s}', '[%s]', '%s'])
        token = rng.choice(["NaN", "Infinity", "-Infinity", "1e400", "-1e400", "1" * 4000, "0x10", "\"\\ud800\"",
                            "\"\\u0000\"", "tru", "nul", "1.", ".5", "--1", "\"" + "\\" * 3 + "\""])
        return "tokens", [(text % token).encode()]
    if r < 0.92:
        return "encoding", [rng.choice([b"\xff\xfe", b"\xc3\x28", b"\xed\xa0\x80", b'{"cmd": "\xed\xa0\x80"}',
                                        '{"cmd":"status"}'.encode("utf-16"), b"\x00" * 10])]
    if r < 0.97:
        return "frames", [_dump(_command(rng)) for _ in range(rng.randint(2, 4))]
    return "valid", [_dump({"cmd": rng.choice(["status", "policies", "engage", "hold", "release"])})]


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
