"""`follower config check FILE`: validate a configuration; exit 2 with one line if it is bad."""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser("config", help="check or show a configuration file")
    csub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    check = csub.add_parser("check", help="validate FILE; exit 2 naming the bad key if it is invalid")
    check.add_argument("file")
    check.set_defaults(handler=_check)
    show = csub.add_parser("show", help="print FILE with every default filled in, as JSON")
    show.add_argument("file")
    show.set_defaults(handler=_show)


def _load(path: str):
    from follower.config import ConfigError, load_config

    try:
        return load_config(path)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def _check(args) -> int:
    _load(args.file)
    print(f"{args.file}: ok")
    return 0


def _show(args) -> int:
    print(_load(args.file).model_dump_json(indent=2))
    return 0
