"""`follower config check FILE`: validate a configuration; exit 2 with one line if it is bad."""

from __future__ import annotations

import sys

from follower.commands.args import InputFile


def register(sub) -> None:
    p = sub.add_parser("config", help="check or show a configuration file")
    csub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    check = csub.add_parser("check", help="validate FILE; exit 2 naming the bad key if it is invalid")
    check.add_argument("file", type=InputFile())
    check.set_defaults(handler=_check)
    show = csub.add_parser("show", help="print FILE with every default filled in, as JSON")
    show.add_argument("file", type=InputFile())
    show.set_defaults(handler=_show)


def _load(path: str):
    """The config, or None after printing the one line of a ConfigError (the caller exits 2)."""
    from follower.config import ConfigError, load_config

    try:
        return load_config(path)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None


def _check(args) -> int:
    from follower.core.plugins import PluginError
    from follower.links import link_class
    from follower.video import camera_class

    config = _load(args.file)
    if config is None:
        return 2
    try:  # the adapters must be installed: a kind that only a missing plugin knows fails here, not in flight
        if config.link.kind != "sim":
            link_class(config.link.kind)
        if config.video.kind != "sim":
            camera_class(config.video.kind)
    except PluginError as exc:
        print(f"error: {args.file}: {exc}", file=sys.stderr)
        return 2
    from follower.daemon.flightlog import log_dir_problem

    problem = log_dir_problem(config.log.dir)  # `follower run` would exit 2 on it
    if problem is not None:
        print(f"error: {args.file}: log.dir {config.log.dir}: {problem}", file=sys.stderr)
        return 2
    print(f"{args.file}: ok")
    return 0


def _show(args) -> int:
    config = _load(args.file)
    if config is None:
        return 2
    print(config.model_dump_json(indent=2))
    return 0
