"""`follower data ...`: dataset tools. `import-bags DIR --out real.h5` converts the authors' ROS 1 bags."""

from __future__ import annotations

import math
import sys

from follower.commands.args import InputPath, Number, OutputFile, add_force, seconds


def register(sub) -> None:
    p = sub.add_parser("data", help="dataset tools (import the authors' ROS bags)")
    dsub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    imp = dsub.add_parser(
        "import-bags",
        help="convert ROS 1 bags (a directory of *.bag, or one bag) into a dataset file",
        description="Convert the authors' ROS 1 bags into the dataset schema: one session per bag, one sample "
        "per camera frame, other topics matched by nearest record time. See docs/import-bags.md.",
    )
    imp.add_argument("source", metavar="DIR", type=InputPath(), help="directory holding *.bag files, or one .bag file")
    imp.add_argument("--out", required=True, type=OutputFile(), help="dataset file to write (HDF5), written atomically")
    add_force(imp, "--out")
    imp.add_argument(
        "--test-sessions",
        default=None,
        metavar="LIST",
        help="comma-separated session numbers (as the bag names carry them) or names for the test split; "
        "default: the paper's 3,4,6,15 when the bag names carry numbers; 'none' for no test split",
    )
    imp.add_argument("--max-gap", type=seconds(0, 10), default=0.1, metavar="S",
                     help="drop a frame whose nearest motion-capture message is farther than S seconds (0.1)")
    imp.add_argument("--max-odom-gap", type=seconds(0, 10), default=0.25, metavar="S",
                     help="the same for the ~5 Hz /bebop/odom (0.25)")
    imp.add_argument("--odom-match", choices=("nearest", "held"), default="nearest",
                     help="match /bebop/odom by nearest record time (as the paper) or hold the latest (as in flight)")
    imp.add_argument("--mocap-twist-frame", choices=("auto", "world", "body"), default="auto",
                     help="frame of the /bebop/mocap_odom twist; auto: child_frame_id rule of REP-103 (auto)")
    imp.add_argument("--head-yaw-offset", type=Number(float, -math.pi, math.pi, "rad"), default=0.0, metavar="RAD",
                     help="added to the head's yaw, for a head rigid body not facing along x (0)")
    imp.add_argument("--no-progress", action="store_true", help="no progress bar")
    imp.set_defaults(handler=_import_bags)


def _parse_test(value: str | None):
    if value is None:
        return None
    if value.strip().lower() in ("", "none"):
        return []
    items = [v.strip() for v in value.split(",") if v.strip()]
    return [int(v) if v.isdigit() else v for v in items]


def _import_bags(args) -> int:
    from follower.learn.bags import BagError, ImportOptions, import_bags
    from follower.dataset import DatasetError

    try:
        options = ImportOptions(
            max_gap=args.max_gap,
            max_odom_gap=args.max_odom_gap,
            odom_match=args.odom_match,
            mocap_twist_frame=args.mocap_twist_frame,
            head_yaw_offset=args.head_yaw_offset,
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    def report(s) -> None:
        dropped = ", ".join(f"{k} {v}" for k, v in s.dropped.items() if v) or "none"
        gaps = ", ".join(f"{k} {v * 1000:.0f} ms" for k, v in s.max_gap.items())
        print(f"{s.name}: {s.frames_kept}/{s.frames_total} frames (dropped: {dropped}; max gaps: {gaps})", flush=True)

    try:
        result = import_bags(
            args.source,
            args.out,
            test_sessions=_parse_test(args.test_sessions),
            options=options,
            progress=not args.no_progress,
            on_session=report,
        )
    except (BagError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for m in result.missing_test:
        print(f"warning: test session {m} matches no bag", file=sys.stderr)
    test = ", ".join(result.test_sessions) or "none"
    print(f"{result.out}: {len(result.sessions)} sessions, {result.frames} frames; test sessions: {test}")
    return 0
