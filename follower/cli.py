"""The `follower` command line. Each command module registers its own sub-commands.

Modules import their heavy dependencies (torch, mujoco) inside their handlers, so `follower --help`
and the ground-station commands stay fast and work with the runtime dependencies alone.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Modules with a `register(subparsers)` function, in the order their commands are listed.
COMMAND_MODULES = (
    "follower.commands.config",
    "follower.commands.run",
    "follower.commands.demo",
    "follower.commands.replay",
    "follower.commands.console",
    "follower.commands.data",
    "follower.commands.sim",
    "follower.commands.learn",
    "follower.commands.experiments",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="follower", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"follower {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _version() -> str:
    from follower import __version__

    return __version__


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
