"""`follower log repair FILE [--out OUT]`: make a flight log cut short by a crash whole again.

A daemon killed mid-flight (SIGKILL, a power cut) leaves its MCAP file without summary and footer:
`follower replay` reads it to its last complete chunk, but seeking readers (mcap's make_reader,
Foxglove's indexed loading) refuse it. Repair rewrites what is readable into a complete file, in place
(written beside it, then renamed) or to --out.
"""

from __future__ import annotations

import sys

from follower.commands.args import InputFile, OutputFile, add_force


def register(sub) -> None:
    p = sub.add_parser("log", help="flight logs: repair one cut short by a crash")
    lsub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    r = lsub.add_parser("repair", help="rewrite a flight log cut short (no footer) into a complete MCAP",
                        description=__doc__.split("\n\n")[0])
    r.add_argument("file", type=InputFile())
    r.add_argument("--out", type=OutputFile(), help="write the repaired log here (default: replace FILE)")
    add_force(r, "--out")
    r.set_defaults(handler=_repair)


def _repair(args) -> int:
    from follower.daemon.flightlog import repair

    try:
        done = repair(args.file, args.out or args.file)
    except (OSError, ValueError) as exc:
        print(f"error: {args.file}: {exc}", file=sys.stderr)
        return 1
    how = "was complete" if done.complete else f"was cut short ({done.stopped or 'no footer'})"
    print(f"{args.out or args.file}: {done.messages} messages; the log {how}")
    return 0
