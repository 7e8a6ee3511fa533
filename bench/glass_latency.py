"""Glass-to-command latency: from the moment a frame is rendered to the moment the command computed from
it reaches the vehicle, through the network camera and the vehicle protocol, next to the same in-process.

    .venv/bin/python -m bench.glass_latency [--paths rtsp sdp inproc] [--seconds 20] [--policy a1]

Paths, in one run, one after the other, each flown by the same policy from ENGAGED:
- rtsp:   `follower sim vehicle --protocol ardupilot --camera-port P --timecode` (its own process; camera
          over follower/sim/vehicles/camera_sender.py's RTSP) and `follower run` (its own process), MAVLink on loopback;
- sdp:    the same with the simulated Bebop: camera as H.264 RTP to the daemon's UDP port, described by
          an SDP file, ARSDK3 on loopback;
- inproc: the simulated world in the daemon's process (`follower demo --realtime`-style: SimCamera and
          SimLink on the wall clock), no encoding and no sockets.

Method (all times on the host's CLOCK_MONOTONIC, which every process here shares):
- render time: the simulated vehicle reads the clock just before rendering a frame and paints it in a
  strip below the picture (follower/video/timecode.py); the daemon's StreamSource reads it back, crops
  the strip and makes it the Frame's time. In process, SimCamera's Frame.received is the same moment.
  (Both render the world as it was `camera_latency`, 60 ms, earlier: a modelled camera delay, not
  counted here.)
- the daemon's flight log records, per tick, the tick's start (`time`), the frame time it used
  (`frame_time`), what it sent (`output`, `command`) and when the send returned (`sent_time`);
- the simulated vehicle logs the receive time of every movement command (SET_ATTITUDE_TARGET, PCMD) and
  hands the log over its side channel ({"cmd": "commands"}).
- Pairing: each engaged tick that sent the policy's command sent exactly one message, just before
  `sent_time`; the last receive after the tick's start and before the window closes (the next tick's
  start, or 10 ms after `sent_time`: loopback delivers in well under a millisecond) is that message.
  An earlier receive in the window is something else (a dead-man hover from the link's own thread
  after a stalled tick). Ticks with no receive in their window are counted as unpaired.
  In process, the command "reaches the vehicle" when SimLink.send is called.
- glass to command = receive - frame_time; it splits into the frame's age when the tick started (the
  video path plus the wait for the tick) and the tick's own work (inference, fence, link) plus delivery.
  The camera and the tick both run at 30 Hz on one clock, so their phase is fixed within a run and
  differs between runs (0 to 33 ms of the frame age): compare paths over more than one run.
- Only engaged ticks that sent the policy's command count; a tick in HOLD (a late inference on a loaded
  machine, a stale frame) sends hover and is left out (the count of those is printed).
Prints min/p50/p90/p99/max per path. No asserts.

Measured here (2 cores shared with other work; 3 runs of 20 s per path, A1, 2026-12-15): glass to
command p50 RTSP 62-78 ms, RTP/SDP 51-80 ms, in process 44-45 ms; p99 70-92, 70-89 and 50-56 ms. The
spread between runs is mostly the camera/tick phase: a run's smallest frame age at a tick (28-61 ms over
the network) is the video path plus that run's least wait for the tick (render to decoded alone is
about 37 ms at 30 fps: bench/video_latency.py).
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
from tests.hil.conftest import start_daemon, start_vehicle
from tests.hil.test_vehicles import take_off_and_engage

PAIR_WITHIN_S = 0.010  # a receive this long after the daemon's send returned is not that send's
NETWORK_PATHS = {"rtsp": "ardupilot", "sdp": "bebop"}
COMMAND_NAMES = {"ardupilot": "SET_ATTITUDE_TARGET", "bebop": "ardrone3.Piloting.PCMD"}


def pair(ticks: list[dict], receives: list[float]) -> tuple[list[tuple[float, float, float]], int, int]:
    """(frame_time, tick start, receive) per engaged policy tick, how many found no receive, and how many
    ticks did not send the policy's command."""
    ticks = sorted(ticks, key=lambda r: r["time"])
    receives = sorted(receives)
    rows, unpaired, other = [], 0, 0
    for tick, following in zip(ticks, ticks[1:] + [None]):
        if tick["state"] != "engaged" or tick["output"] != "policy" or tick["command"] is None \
                or tick["frame_time"] is None:
            other += 1
            continue
        end = min(following["time"] if following else float("inf"), tick["sent_time"] + PAIR_WITHIN_S)
        i = bisect.bisect_left(receives, end) - 1  # the last receive before the window closes
        if i >= 0 and receives[i] >= tick["time"]:
            rows.append((tick["frame_time"], tick["time"], receives[i]))
        else:
            unpaired += 1
    return rows, unpaired, other


def flight_ticks(log_dir: Path) -> list[dict]:
    from follower.daemon.flightlog import read_flight

    logs = sorted(log_dir.rglob("*.mcap"))
    if not logs:
        sys.exit(f"no flight log under {log_dir}")
    return [value for topic, _, value in read_flight(logs[-1], decode_frames=False) if topic == "/tick"]


def network(path: str, seconds: float, policy: str, tmp: Path) -> tuple[list, int, str]:
    protocol = NETWORK_PATHS[path]
    vehicle = start_vehicle(protocol, tmp)
    daemon = start_daemon(vehicle, tmp, policy)
    try:
        take_off_and_engage(vehicle, daemon)
        start = time.monotonic()
        time.sleep(seconds)
        end = time.monotonic()
        video = daemon.status()["video"]
        receives = [t for t, name, _ in vehicle.truth.commands() if name == COMMAND_NAMES[protocol] and start <= t <= end]
    finally:
        daemon.process.stop()  # SIGTERM: the flight log is closed
        vehicle.process.stop()
    ticks = [t for t in flight_ticks(tmp / "flights") if start <= t["time"] <= end]
    rows, unpaired, other = pair(ticks, receives)
    note = (f"{other} ticks without the policy's command; video {video.get('source_size')}, "
            f"{video.get('timecode_misses')} time codes unread")
    return rows, unpaired, note


def in_process(seconds: float, policy: str) -> tuple[list, int, str]:
    from follower.config import parse_config
    from follower.daemon.clock import MonotonicClock
    from follower.daemon.runtime import Daemon
    from follower.policy.registry import load_policies
    from follower.sim.devices import simulated_world

    config = parse_config({"policies": {"dir": str(ROOT / "policies"), "load": [policy], "active": policy}})
    clock = MonotonicClock()
    _, camera, link = simulated_world(0, clock)
    daemon = Daemon(config, camera, link, load_policies(ROOT / "policies", [policy]), clock)
    sends: list[float] = []
    rows: list[tuple[float, float, float]] = []
    unpaired, other = [0], [0]
    send = link.send

    def timed_send(command, now):
        send(command, now)
        sends.append(time.monotonic())  # the command is the vehicle's from here on

    link.send = timed_send  # hover() goes through it too

    def on_tick(record):
        if record.state == "engaged" and record.output == "policy" and daemon.last_frame is not None:
            if sends and record.time <= sends[-1] <= record.sent_time:
                rows.append((daemon.last_frame.received, record.time, sends[-1]))
            else:
                unpaired[0] += 1
        elif rows or unpaired[0]:  # once engaged: a tick that held
            other[0] += 1

    daemon.on_tick = on_tick

    async def fly():
        flying = asyncio.ensure_future(daemon.run())
        deadline = time.monotonic() + 15.0
        while daemon.supervisor.state.value != "engaged":
            if time.monotonic() > deadline:
                sys.exit("in process: the daemon did not engage")
            daemon.request("engage")
            await asyncio.sleep(0.2)
        await asyncio.sleep(seconds)
        daemon.stop()
        await flying

    asyncio.run(fly())
    return rows, unpaired[0], f"{other[0]} ticks without the policy's command, {daemon.stats.deadline_misses} deadline misses"


def report(path: str, rows: list, unpaired: int, note: str) -> None:
    if not rows:
        print(f"{path:>6}: nothing measured ({unpaired} ticks unpaired; {note})")
        return
    a = np.array(rows) * 1000.0
    total, age, work = a[:, 2] - a[:, 0], a[:, 1] - a[:, 0], a[:, 2] - a[:, 1]

    def stats(x):
        return (f"min {x.min():5.1f}  p50 {np.percentile(x, 50):5.1f}  p90 {np.percentile(x, 90):5.1f}  "
                f"p99 {np.percentile(x, 99):5.1f}  max {x.max():5.1f}")

    print(f"{path:>6}: glass to command  {stats(total)} ms   ({len(a)} commands, {unpaired} unpaired; {note})")
    print(f"{'':>6}  frame age at tick {stats(age)} ms")
    print(f"{'':>6}  tick to received  {stats(work)} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--paths", nargs="+", choices=("rtsp", "sdp", "inproc"), default=["rtsp", "sdp", "inproc"])
    parser.add_argument("--seconds", type=float, default=20.0, help="seconds of engaged flight per path")
    parser.add_argument("--policy", default="a1")
    args = parser.parse_args()
    if not 1.0 <= args.seconds <= 600.0:
        parser.error("--seconds must be 1..600")
    results = []
    for path in args.paths:
        if path == "inproc":
            results.append((path, *in_process(args.seconds, args.policy)))
        else:
            with tempfile.TemporaryDirectory() as tmp:
                results.append((path, *network(path, args.seconds, args.policy, Path(tmp))))
    print(f"glass (render) to command received by the vehicle, policy {args.policy}, {args.seconds:g} s per path:")
    for result in results:
        report(*result)


if __name__ == "__main__":
    main()
