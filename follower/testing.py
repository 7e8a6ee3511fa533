"""Test doubles: real implementations of the daemon's I/O contracts (follower.core.io, follower.policy.base)
that are cheap, for the tests and the benches, and the console's request generator for fuzzing it.

- `StillCamera`: a FrameSource whose newest frame is always a fresh, still grey gradient;
- `HoveringLink`: a Link to a vehicle hovering at the box centre that accepts commands and counts them;
- `StillPolicy`: a Policy that commands zero and keeps the controller parameters it is given;
- `build_daemon`: a Daemon on the wall clock with these (the tick rate measured is the daemon's, not a
  renderer's);
- `generate`: one generated console request (random bytes and JSON, mutated commands, bracket bombs,
  bad encodings, several frames), as (category, frames);
- `fuzz_console`: those requests from another process against a live daemon's console
  (bench/fuzz_console.py runs it long, tests/test_fuzz.py briefly).
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing as mp
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from follower.config import parse_config
from follower.core.controller import ControllerParams
from follower.core.io import VEHICLE_ACTIONS, Connection, Frame, LinkHealth, OdometrySample, VideoHealth
from follower.core.types import IMAGE_SHAPE, Odometry
from follower.daemon.console import COMMANDS, MAX_REQUEST, MAX_WIRE
from follower.policy.base import Outputs, Policy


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
    """(daemon, config, camera, link): a Daemon on the wall clock with the minimal world above, built
    as every daemon is (follower.compose.build)."""
    from follower.compose import Devices, build
    from follower.daemon.clock import MonotonicClock

    config = parse_config({
        "daemon": {"rate_hz": rate_hz},
        "policies": {"load": ["still", "other"], "active": "still"},
        "console": {"command": "tcp://127.0.0.1:*", "status": "tcp://127.0.0.1:*", "unauthenticated_loopback": True},
    })
    clock = MonotonicClock()
    camera, link = StillCamera(clock), HoveringLink(clock)
    policies = {"still": StillPolicy("still"), "other": StillPolicy("other")}
    return build(config, clock, Devices(camera, link), policies=policies, on_tick=on_tick).daemon, config, camera, link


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


# -- the console fuzzer: a client process, and a run against a live daemon ------------------------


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


@dataclass
class ConsoleFuzz:
    """What a console fuzz run saw: the client's counts (`result`: tried, answered, hangs, malformed,
    dropped_by_design, categories, t0, t1, seconds; empty if the run crashed before it reported), the
    daemon's crashes, every tick's time, and the daemon, services and link that were fuzzed."""

    result: dict
    crashes: int
    times: list
    daemon: Any
    services: Any
    link: Any


def fuzz_console(requests: int, clients: int, rate_hz: float = 30.0, seed: int = 0, hang_s: float = 5.0) -> ConsoleFuzz:
    """Fuzz the console of a live daemon (build_daemon, on the wall clock, engaged) with `requests`
    generated requests from a separate process over `clients` REQ sockets at once."""
    from follower.daemon.app import Services, run_daemon
    from follower.daemon.console import ConsoleServer

    times: list[float] = []
    daemon, config, camera, link = build_daemon(rate_hz, on_tick=lambda r: times.append(r.time))
    services = Services(daemon, None)
    crashes = 0
    result: dict = {}

    async def fly():
        nonlocal result
        console = ConsoleServer(config.console, services.handle)
        spawn = mp.get_context("spawn")
        queue = spawn.Queue()
        proc = spawn.Process(target=fuzz_client,
                             args=(console.command_endpoint, requests, clients, seed, hang_s, queue))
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
    return ConsoleFuzz(result, crashes, times, daemon, services, link)

