"""`follower config check [FILE]`: will the daemon start with this config? Exit 2 with one line per problem.
`follower config show [FILE]`: the config with every default filled in.

Without FILE: the config `follower run` would use (follower.config.config_search_path).
"""

from __future__ import annotations

import sys

from follower.commands.args import InputFile


def register(sub) -> None:
    p = sub.add_parser("config", help="check or show a configuration file")
    csub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    check = csub.add_parser("check", help="exit 2 naming each bad key, missing file or taken port the daemon would fail on")
    check.add_argument("file", type=InputFile(), nargs="?", help="default: where `follower run` looks")
    check.add_argument("--live", action="store_true", help="also the live view's port (as `follower run --live`)")
    check.add_argument("--no-ports", action="store_true",
                       help="do not try the ports (while the daemon runs it holds them; on another machine)")
    check.set_defaults(handler=_check)
    show = csub.add_parser("show", help="print FILE with every default filled in, as JSON")
    show.add_argument("file", type=InputFile(), nargs="?", help="default: where `follower run` looks")
    show.set_defaults(handler=_show)


def _load(args):
    """(path, config), or None after printing the one line of a ConfigError (the caller exits 2)."""
    from follower.config import ConfigError, find_config, load_config, no_config_message

    path = find_config(args.file)
    if path is None:
        print(f"error: {no_config_message()}", file=sys.stderr)
        raise SystemExit(2)
    try:
        return path, load_config(path)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None


def _check(args) -> int:
    from follower.core.plugins import PluginError
    from follower.daemon.preflight import problems
    from follower.links import link_class
    from follower.video import camera_class

    loaded = _load(args)
    if loaded is None:
        return 2
    path, config = loaded
    try:  # the adapters must be installed: a kind that only a missing plugin knows fails here, not in flight
        if config.link.kind != "sim":
            link_class(config.link.kind)
        if config.video.kind != "sim":
            camera_class(config.video.kind)
    except PluginError as exc:
        print(f"error: {path}: {exc}", file=sys.stderr)
        return 2
    found = problems(config, live=True if args.live else None, bind=not args.no_ports)
    for problem in found:
        print(f"error: {path}: {problem}", file=sys.stderr)
    if found:
        return 2
    print(f"{path}: ok")
    return 0


def _show(args) -> int:
    loaded = _load(args)
    if loaded is None:
        return 2
    print(loaded[1].model_dump_json(indent=2))
    return 0
