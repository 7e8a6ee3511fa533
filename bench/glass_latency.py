"""Glass to command: a frame's render to the command computed from it reaching the vehicle, stage by stage.

    follower bench latency [--paths rtsp sdp inproc] [--seconds 20] [--policy a1] [--json PATH]
    python -m bench glass_latency ...   (the same)

Through the network camera and the vehicle protocol, next to the same in process.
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
- glass to command = receive - frame_time, in stages that add up to it (the tick record's
  frame_arrived and frame_received, its inference_ms):
  encode_network  time code to the picture's last packet in our decoder (GStreamer says when): the
                  simulated camera's render (the code is read before it), x264, RTP, the loopback hop;
  decode          that last packet to the decoded picture in the daemon (depacketise, avdec_h264, the pipe);
  video           the two together (in process 0: the frame is the daemon's when rendered);
  wait            decoded to the tick's start: preprocessing, the hand-off to the loop, the rate limit
                  (in process also the render, which SimCamera stamps before it renders);
  inference       the policy's step in the inference thread;
  send            the rest: supervisor, fence, the link's encoding, delivery to the vehicle.
- Only engaged ticks that sent the policy's command count; a tick in HOLD (a late inference on a loaded
  machine, a stale frame) sends hover and is left out (the count of those is printed).
Prints p50/p99/min/max per path and stage, with the CPU and the load average before and after; its
figures (--json) are the same: {"rtsp": {"p50_ms", "p99_ms", ..., "stages": {...}}, "sdp": ..., "in_process": ...}.
No asserts.
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import ROOT, need_gstreamer, policy_name, positive, standalone
from tests.hil.conftest import start_daemon, start_vehicle
from tests.hil.test_vehicles import take_off_and_engage

PAIR_WITHIN_S = 0.010  # a receive this long after the daemon's send returned is not that send's
NETWORK_PATHS = {"rtsp": "ardupilot", "sdp": "bebop"}
COMMAND_NAMES = {"ardupilot": "SET_ATTITUDE_TARGET", "bebop": "ardrone3.Piloting.PCMD"}


def pair(ticks: list[dict], receives: list[float]) -> tuple[list[tuple], int, int]:
    """A row (STAGE_TIMES) per engaged policy tick, how many found no receive, and how many ticks did not
    send the policy's command."""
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
            rows.append(row(tick["frame_time"], tick.get("frame_arrived"), tick.get("frame_received"), tick["time"],
                            tick.get("inference_ms"), receives[i]))
        else:
            unpaired += 1
    return rows, unpaired, other


# Per command, in seconds: glass (render), the frame's last packet in, decoded, tick start, inference
# (its duration), received by the vehicle. None where a path has no such moment (in process: no
# packets), which makes that stage NaN.
STAGE_TIMES = ("glass", "arrived", "received", "tick", "inference", "receive")


def row(glass, arrived, received, tick, inference_ms, receive) -> tuple:
    nan = float("nan")
    return (glass, nan if arrived is None else arrived, glass if received is None else received, tick,
            nan if inference_ms is None else inference_ms / 1000.0, receive)


def stages(rows: list[tuple]) -> dict[str, np.ndarray]:
    """Each stage's duration per command, ms: they add up to glass-to-command (NaN stages left out)."""
    a = np.array(rows, dtype=np.float64) * 1000.0
    glass, arrived, received, tick, inference, receive = a.T
    has_packets = np.isfinite(arrived)
    return {
        "glass_to_command": receive - glass,
        # From the time code (read before rendering: the simulated camera's render is in it) to the
        # picture's last packet in our decoder: render, encode, packetise, the loopback hop.
        "encode_network": np.where(has_packets, arrived - glass, np.nan),
        "decode": np.where(has_packets, received - arrived, np.nan),  # depacketise, decode, to our process
        "video": received - glass,  # the three above (in process: 0, the frame is ours when rendered)
        "wait": tick - received,  # preprocess, the hand-off to the loop, the rate limit
        "inference": inference,
        "send": receive - tick - inference,  # supervisor, fence, the link's encoding, delivery
    }


def summary(rows: list[tuple], unpaired: int, note: str) -> dict:
    """The JSON of one path: glass-to-command p50/p99 and each stage's."""
    if not rows:
        return {"commands_count": 0, "unpaired_count": unpaired, "note": note}
    split = stages(rows)
    total = split.pop("glass_to_command")

    def figures(x):
        x = x[np.isfinite(x)]
        if not len(x):
            return None
        return {"p50_ms": round(float(np.percentile(x, 50)), 2), "p99_ms": round(float(np.percentile(x, 99)), 2),
                "min_ms": round(float(x.min()), 2), "max_ms": round(float(x.max()), 2)}

    return {**figures(total), "commands_count": len(rows), "unpaired_count": unpaired, "note": note,
            "stages": {name: figures(x) for name, x in split.items()}}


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
    from follower.compose import build
    from follower.config import parse_config
    from follower.daemon.clock import MonotonicClock

    config = parse_config({"policies": {"dir": str(ROOT / "policies"), "load": [policy], "active": policy}})
    parts = build(config, MonotonicClock())  # the simulated world of seed 0, the policy loaded as `follower run` does
    daemon, link = parts.daemon, parts.devices.link
    sends: list[float] = []
    rows: list[tuple] = []
    unpaired, other = [0], [0]
    send = link.send

    def timed_send(command, now):
        send(command, now)
        sends.append(time.monotonic())  # the command is the vehicle's from here on

    link.send = timed_send  # hover() goes through it too

    def on_tick(record):
        if record.state == "engaged" and record.output == "policy" and daemon.last_frame is not None:
            if sends and record.time <= sends[-1] <= record.sent_time:
                frame = daemon.last_frame  # rendered (the glass) and ours at once: no packets, no decoding
                rows.append(row(frame.received, None, frame.received, record.time, record.inference_ms, sends[-1]))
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


def report(path: str, result: dict) -> None:
    if not result["commands_count"]:
        print(f"{path:>10}: nothing measured ({result['unpaired_count']} ticks unpaired; {result['note']})")
        return

    def line(f):
        return (f"p50 {f['p50_ms']:5.1f}  p99 {f['p99_ms']:5.1f}  min {f['min_ms']:5.1f}  max {f['max_ms']:5.1f}"
                if f else "(not measured on this path)")

    print(f"{path:>10}: glass to command {line(result)} ms   ({result['commands_count']} commands, "
          f"{result['unpaired_count']} unpaired; {result['note']})")
    for name, f in result["stages"].items():
        print(f"{'':>10}  {name:<15} {line(f)}")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--paths", nargs="+", choices=("rtsp", "sdp", "inproc"), default=["rtsp", "sdp", "inproc"])
    parser.add_argument("--seconds", type=positive(float, high=600.0), default=20.0,
                        help="seconds of engaged flight per path")
    parser.add_argument("--policy", type=policy_name, default="a1", help="a name under policies/")
    args = parser.parse_args(argv)
    if set(args.paths) - {"inproc"}:
        need_gstreamer()
    load_before, figures = os.getloadavg()[0], {}
    for path in args.paths:
        if path == "inproc":
            figures["in_process"] = summary(*in_process(args.seconds, args.policy))
        else:
            with tempfile.TemporaryDirectory() as tmp:
                figures[path] = summary(*network(path, args.seconds, args.policy, Path(tmp)))
    print(f"glass (render) to command received by the vehicle, policy {args.policy}, {args.seconds:g} s per path "
          f"({os.cpu_count()} cores, load {load_before:.2f} before, {os.getloadavg()[0]:.2f} after):")
    for path in ("rtsp", "sdp", "in_process"):
        if path in figures:
            report(path, figures[path])
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
