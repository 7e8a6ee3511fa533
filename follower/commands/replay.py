"""`follower replay FLIGHT.mcap --policy a2`: run a policy offline over a recorded flight.

Feeds every logged frame and odometry reading of the flight to the policy, exactly as the tick did,
and prints how its commands would have differed from those the flying policy produced (before the
fence), per control variable and per flying policy. Frames are logged as JPEG, so replaying the
very policy that flew shows the small difference JPEG alone makes. A log cut short (a killed daemon,
a full disk) is replayed up to its last complete chunk, with a warning saying how many ticks that is.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

from follower.commands.args import InputDir, InputFile, OutputFile, add_force
from follower.core.types import CONTROL_FIELDS


def register(sub) -> None:
    p = sub.add_parser("replay", help="run a policy offline over a recorded flight and compare its commands")
    p.add_argument("flight", type=InputFile(), help="flight log (.mcap)")
    p.add_argument("--policy", required=True, help="a policy name under --policies, or a policy folder")
    p.add_argument("--policies", type=InputDir(), default="policies")
    p.add_argument("--csv", type=OutputFile(), help="write tick, flying policy, logged and replayed commands here")
    add_force(p, "--csv")
    p.set_defaults(handler=run)


def ticks_with_frames(reader) -> tuple[list[tuple[dict, np.ndarray]], int]:
    """The (tick record, frame) pairs of a flight log that can be replayed (matched by log time), and
    how many ticks it holds. A log cut short (a killed daemon, a full disk) is read to its last
    complete chunk; `reader.complete` then says False (see truncation)."""
    frames, ticks = {}, []
    for topic, log_time, value in reader:
        if topic == "/frame":
            frames[log_time] = value
        elif topic == "/tick":
            ticks.append((log_time, value))
    pairs = []
    for log_time, record in ticks:
        frame = frames.get(log_time)
        if frame is not None and record.get("odom") is not None and record.get("raw") is not None:
            pairs.append((record, frame))
    return pairs, len(ticks)


def truncation(reader, ticks: int) -> str | None:
    """One line when the log lacks its footer (the writer did not close it), else None."""
    if reader.complete:
        return None
    why = f" ({reader.stopped})" if reader.stopped else " (no footer)"
    return f"{reader.path}: truncated{why}: recovered {ticks} ticks, up to its last complete chunk"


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
    from follower.daemon.flightlog import FlightReader

    reader = FlightReader(args.flight)
    try:
        pairs, ticks = ticks_with_frames(reader)
    except (ValueError, TypeError, AttributeError) as exc:  # records that are not ours: bad JSON, no image
        print(f"error: {args.flight}: not a follower flight log: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    if not ticks and "InvalidMagic" in (reader.stopped or ""):
        print(f"error: {args.flight}: not an MCAP flight log", file=sys.stderr)
        return 2
    cut = truncation(reader, ticks)
    rows = []
    for record, frame in pairs:
        replayed = policy.step(frame, record["odom"]).control
        rows.append((record["tick"], record["policy"], np.array(record["raw"], dtype=float), replayed))
    if not rows:
        why = f"; {cut}" if cut else ""
        print(f"error: {args.flight}: no tick with a frame, odometry and a policy output to replay{why}", file=sys.stderr)
        return 2
    if cut:
        print(f"warning: {cut}", file=sys.stderr)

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
