"""`follower sim ...`: generate the synthetic dataset, look at it, describe it.

    follower sim acquire --users 15 --minutes 3 --seed S --workers 2 --out data.h5
    follower sim preview data.h5 --out preview.png
    follower sim card data.h5 --out docs/
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("sim", help="the simulated world: generate, preview and describe synthetic datasets")
    ssub = p.add_subparsers(dest="action", metavar="ACTION", required=True)

    a = ssub.add_parser("acquire", help="record synthetic sessions into an HDF5 dataset")
    a.add_argument("--users", type=int, default=15, help="sessions, one per simulated user")
    a.add_argument("--minutes", type=float, default=3.0, help="minutes per session (30 frames/s)")
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--workers", type=int, default=2, help="processes, one renderer each")
    a.add_argument("--test-sessions", type=int, default=3, help="whole sessions kept for test")
    a.add_argument("--supersample", type=int, default=2, help="render at this multiple, then shrink")
    a.add_argument("--out", required=True, help="output .h5 (written atomically)")
    a.add_argument("--no-progress", action="store_true")
    a.set_defaults(handler=_acquire)

    v = ssub.add_parser("preview", help="contact sheet of frames with the head's projection and the labels")
    v.add_argument("file")
    v.add_argument("--out", required=True, help="output .png")
    v.add_argument("--frames", type=int, default=24)
    v.add_argument("--columns", type=int, default=6)
    v.add_argument("--seed", type=int, default=0, help="which frames are picked")
    v.set_defaults(handler=_preview)

    c = ssub.add_parser("card", help="figures and statistics for the dataset card (docs/dataset.md)")
    c.add_argument("file")
    c.add_argument("--out", default="docs", help="folder; figures go to OUT/img/")
    c.set_defaults(handler=_card)


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def writable_output(path: str | Path) -> str | None:
    """None if `path` can be created, else a message naming it."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        return f"{path}: is a directory"
    if not parent.is_dir():
        return f"{path}: cannot write: folder {parent} does not exist"
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        return f"{path}: cannot write: permission denied"
    return None


def _on_sigterm(signum, frame):
    # `kill` gets the same clean-up as Ctrl-C: the .partial file is removed and nothing is left.
    raise KeyboardInterrupt


def _acquire(args) -> int:
    from follower.learn.dataset import DatasetError
    from follower.sim.acquire import AcquireConfig, WorkerError, acquire

    from follower.sim.acquire import MAX_MINUTES

    if args.users < 1 or args.minutes <= 0 or args.workers < 1 or args.supersample < 1:
        return _fail("--users, --minutes, --workers and --supersample must be positive")
    if args.minutes > MAX_MINUTES:
        return _fail(f"--minutes must be at most {MAX_MINUTES:g} per session (record more users instead)")
    problem = writable_output(args.out)
    if problem:
        return _fail(problem)
    config = AcquireConfig(
        users=args.users,
        minutes=args.minutes,
        seed=args.seed,
        test_sessions=args.test_sessions,
        supersample=args.supersample,
    )
    signal.signal(signal.SIGTERM, _on_sigterm)
    import time

    t0 = time.monotonic()
    try:
        path = acquire(args.out, config, workers=args.workers, show_progress=not args.no_progress)
    except DatasetError as exc:
        return _fail(str(exc))
    except WorkerError as exc:
        print(f"error: {args.out}: not written: {exc}", file=sys.stderr)
        return 1
    elapsed = time.monotonic() - t0
    frames = config.users * config.frames
    print(f"{path}: {config.users} sessions, {frames} frames in {elapsed:.1f} s ({frames / elapsed:.1f} frames/s)")
    return 0


def _preview(args) -> int:
    from follower.learn.dataset import DatasetError
    from follower.sim.card import contact_sheet, save_png

    problem = writable_output(args.out)
    if problem:
        return _fail(problem)
    try:
        sheet = contact_sheet(args.file, frames=args.frames, columns=args.columns, seed=args.seed)
        save_png(args.out, sheet)
    except DatasetError as exc:
        return _fail(str(exc))
    print(f"{args.out}: {args.frames} frames from {args.file}")
    return 0


def _card(args) -> int:
    from follower.learn.dataset import DatasetError
    from follower.sim.card import make_card

    try:
        written = make_card(args.file, args.out)
    except DatasetError as exc:
        return _fail(str(exc))
    for p in written:
        print(p)
    return 0
