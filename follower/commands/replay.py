"""`follower replay FLIGHT.mcap --policy a2`: run a policy offline over a recorded flight.

Feeds every logged frame and odometry reading of the flight to the policy, exactly as the tick did,
and prints how its commands would have differed from those the flying policy produced (before the
fence), per control variable and per flying policy. Frames are logged as JPEG, so replaying the
very policy that flew shows the small difference JPEG alone makes.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

from follower.core.types import CONTROL_FIELDS


def register(sub) -> None:
    p = sub.add_parser("replay", help="run a policy offline over a recorded flight and compare its commands")
    p.add_argument("flight", type=Path, help="flight log (.mcap)")
    p.add_argument("--policy", required=True, help="a policy name under --policies, or a policy folder")
    p.add_argument("--policies", type=Path, default=Path("policies"))
    p.add_argument("--csv", type=Path, help="write tick, flying policy, logged and replayed commands here")
    p.set_defaults(handler=run)


def ticks_with_frames(path: Path):
    """(tick record, frame) pairs from a flight log, matched by log time."""
    from follower.daemon.flightlog import read_flight

    frames, ticks = {}, []
    for topic, log_time, value in read_flight(path):
        if topic == "/frame":
            frames[log_time] = value
        elif topic == "/tick":
            ticks.append((log_time, value))
    for log_time, record in ticks:
        frame = frames.get(log_time)
        if frame is not None and record.get("odom") is not None and record.get("raw") is not None:
            yield record, frame


def run(args) -> int:
    from follower.policy.base import PolicyError
    from follower.policy.onnx import ModelError
    from follower.policy.registry import load_policy

    folder = Path(args.policy) if Path(args.policy).is_dir() else args.policies / args.policy
    try:
        policy = load_policy(folder)
    except (PolicyError, ModelError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.flight.is_file():
        print(f"error: {args.flight}: no such file", file=sys.stderr)
        return 2
    rows = []
    for record, frame in ticks_with_frames(args.flight):
        replayed = policy.step(frame, record["odom"]).control
        rows.append((record["tick"], record["policy"], np.array(record["raw"], dtype=float), replayed))
    if not rows:
        print(f"error: {args.flight}: no tick with a frame, odometry and a policy output to replay", file=sys.stderr)
        return 2

    print(f"replayed {policy.name} ({policy.manifest.approach}) over {len(rows)} ticks of {args.flight}")
    print(f"{'flying':>8} {'ticks':>6}  " + "  ".join(f"{'|d' + v + '|':>8} {'rms':>6}" for v in CONTROL_FIELDS))
    for name in sorted({r[1] for r in rows}) + ["all"]:
        sel = [r for r in rows if name in ("all", r[1])]
        d = np.array([r[3] - r[2] for r in sel])
        cells = "  ".join(f"{np.mean(np.abs(d[:, i])):8.3f} {np.sqrt(np.mean(d[:, i] ** 2)):6.3f}" for i in range(4))
        print(f"{name:>8} {len(sel):6d}  {cells}")
    print("mean absolute and RMS difference, replayed minus flown (m/s², m/s, rad/s)")
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["tick", "flying"] + [f"flown_{v}" for v in CONTROL_FIELDS] + [f"replayed_{v}" for v in CONTROL_FIELDS])
            for tick, name, flown, replayed in rows:
                w.writerow([tick, name, *np.round(flown, 6), *np.round(replayed, 6)])
        print(f"wrote {args.csv}")
    return 0
