"""`follower demo`: the daemon flies the simulated world, switching approaches through its console.

A scripted user stands, sidesteps, turns and steps about (follower.sim.flight.ScriptedUser). The daemon
starts passive; a scripted operator, talking to the daemon's own ZMQ console like `follower console`
does, engages A1, switches to A2 and then A3, and finally holds. Runs on a virtual clock by default
(as fast as the CPU allows, identical physics); `--realtime` runs on the wall clock.

Writes to --out: summary.json, flight.mcap (the flight log) and camera.mp4 (the camera view with the
commands overlaid).
"""

from __future__ import annotations

import asyncio
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from follower.commands.args import SEED, InputDir, OutputDir, add_force, seconds
from follower.core.jsonable import to_json
from follower.shipped import POLICIES

SEGMENTS = ("a1", "a2", "a3")
OUTPUTS = ("summary.json", "flight.mcap", "camera.mp4")


def register(sub) -> None:
    p = sub.add_parser("demo", help="fly the simulated demo: A1, then A2, then A3, through the console")
    # At least 6 s: two per approach, the first second passive; at most an hour of simulated flight.
    p.add_argument("--duration", type=seconds(6.0, 3600.0, above=False), default=72.0,
                   help="seconds of flight (split among A1, A2, A3)")
    p.add_argument("--out", type=OutputDir(*OUTPUTS), default="runs/demo",
                   help="folder for summary.json, flight.mcap, camera.mp4")
    p.add_argument("--policies", type=InputDir(), default=str(POLICIES),
                   help="folder holding a1/, a2/, a3/ (default: the policies installed with the package)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--realtime", action="store_true", help="run on the wall clock instead of a virtual one")
    p.add_argument("--no-video", action="store_true", help="do not write camera.mp4")
    add_force(p, "outputs in --out")
    p.set_defaults(handler=run)


class Operator:
    """The scripted operator: real console requests over ZMQ, sent at given flight times."""

    def __init__(self, endpoint: str, clock, script: list[tuple[float, dict]]):
        import zmq.asyncio

        self.context = zmq.asyncio.Context()
        self.endpoint = endpoint
        self.clock = clock
        self.script = script
        self.replies: list[tuple[float, dict, dict]] = []

    async def run(self, start: float) -> None:
        import zmq

        sock = self.context.socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(self.endpoint)
        try:
            for at, request in self.script:
                await self.clock.wait_until(start + at)
                await sock.send_json(request)
                reply = await asyncio.wait_for(sock.recv_json(), timeout=5.0)
                self.replies.append((self.clock.now() - start, request, reply))
        finally:
            sock.close()
            self.context.term()


class Recorder:
    """Per tick: the true errors of the flight, by approach, and the overlaid camera frames."""

    def __init__(self, flight, video: bool):
        self.flight = flight
        self.video = video
        self.frames: list[np.ndarray] = []
        self.errors: dict[str, list[tuple[float, float, float]]] = {}

    def __call__(self, record, frame) -> None:
        if record.state == "engaged":
            self.errors.setdefault(record.policy, []).append(self.flight.errors())
        if self.video and frame is not None:
            self.frames.append(overlay(frame, record))

    def summary(self, stats, period: float) -> dict:
        from follower.experiments.closed_loop import error_summary

        approaches = {name: error_summary(rows, period) for name, rows in self.errors.items()}
        return {"ticks": stats.ticks, "deadline_misses": stats.deadline_misses,
                "late_inferences": stats.late_inferences, "approaches": approaches}


def overlay(image: np.ndarray, record) -> np.ndarray:
    """The 108x60 camera frame at 4x, with the approach, state, estimated head and command drawn on it
    (the same overlay the flight log and the live view carry as /annotations)."""
    from follower.daemon.overlay import draw

    return draw(image, record, scale=4)


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> None:
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (432, 240))
    if not writer.isOpened():
        raise OSError(f"{path}: cannot open an MP4 writer")
    for f in frames:
        writer.write(f)
    writer.release()


def run(args) -> int:
    from follower.compose import BuildError

    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"error: {args.out}: {exc.strerror}", file=sys.stderr)
        return 2
    sockets = Path(tempfile.mkdtemp(prefix="follower-demo-"))
    try:
        return _fly(args, sockets)
    except BuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        shutil.rmtree(sockets, ignore_errors=True)


def _fly(args, sockets: Path) -> int:
    from follower.compose import build
    from follower.config import parse_config
    from follower.daemon.clock import MonotonicClock, VirtualClock
    from follower.progress import Heartbeat, say

    config = parse_config({
        # On the virtual clock simulated time stands still while the CPU works, so the inference
        # deadline would only measure how loaded this machine is; on the wall clock it applies.
        "daemon": {"inference_deadline_ms": 25 if args.realtime else 1000},
        "policies": {"dir": str(args.policies), "load": list(SEGMENTS), "active": "a1"},
        # ipc:// sockets in a private (0700) folder of this run: no other user can reach the demo's console.
        "console": {"command": f"ipc://{sockets}/console.sock", "status": f"ipc://{sockets}/status.sock"},
        "log": {"dir": str(args.out), "frames": True},
    })
    clock = MonotonicClock() if args.realtime else VirtualClock(0.0)
    parts = build(config, clock, seed=args.seed, flight_log=args.out / "flight.mcap", console=True)
    daemon = parts.daemon
    recorder = Recorder(parts.devices.world, video=not args.no_video)
    heartbeat = Heartbeat("demo", every=5.0)
    start_time = clock.now()

    def on_tick(record) -> None:
        recorder(record, daemon.last_frame.image if daemon.last_frame else None)
        heartbeat.beat(f"{record.time - start_time:.0f} of {args.duration:g} s flown ({record.policy}, {record.state})")

    daemon.on_tick = on_tick
    say(f"demo: flying {args.duration:g} s of the simulated world on {'the wall' if args.realtime else 'a virtual'} "
        f"clock: A1, A2, A3 in turn")
    segment = args.duration / len(SEGMENTS)
    script = [(1.0, {"cmd": "engage"})]
    script += [(i * segment, {"cmd": "use", "policy": name}) for i, name in enumerate(SEGMENTS) if i]
    script += [(args.duration - 0.5, {"cmd": "hold"})]

    async def main():
        operator = Operator(parts.console.command_endpoint, clock, script)
        start = clock.now()
        try:
            flying = asyncio.ensure_future(parts.run(duration=args.duration, handle_signals=False))
            await operator.run(start)
            return await flying, operator
        finally:
            parts.close()

    stats, operator = asyncio.run(main())
    summary = recorder.summary(stats, daemon.period)
    summary["operator"] = [{"t": round(t, 3), "request": req, "reply": rep.get("message", rep)} for t, req, rep in operator.replies]
    (args.out / "summary.json").write_text(to_json(summary, indent=2) + "\n")
    if recorder.frames:
        write_video(args.out / "camera.mp4", recorder.frames, config.daemon.rate_hz)

    print(f"{'approach':>8} {'seconds':>8} {'dist err':>9} {'angle err':>10} {'facing err':>11}   (medians; m, rad)")
    for name, a in summary["approaches"].items():
        print(f"{name:>8} {a['seconds']:8.1f} {a['distance_error_median']:9.3f} {a['angle_error_median']:10.3f} "
              f"{a['facing_error_median']:11.3f}")
    print(f"ticks {stats.ticks}, deadline misses {stats.deadline_misses}, late inferences {stats.late_inferences}")
    print(f"wrote {args.out / 'summary.json'}, {args.out / 'flight.mcap'}" + ("" if args.no_video else f", {args.out / 'camera.mp4'}"))
    return 0

