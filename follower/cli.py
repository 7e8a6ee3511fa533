"""The `follower` command line. Each command module registers its own sub-commands.

Modules import their heavy dependencies (torch, mujoco) inside their handlers, so `follower --help`
and the ground-station commands stay fast and work with the runtime dependencies alone.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from follower.commands.args import Parser, check_outputs

# Modules with a `register(subparsers)` function, in the order their commands are listed.
COMMAND_MODULES = (
    "follower.commands.config",
    "follower.commands.run",
    "follower.commands.demo",
    "follower.commands.replay",
    "follower.commands.log",
    "follower.commands.console",
    "follower.commands.mavlink",
    "follower.commands.station",
    "follower.commands.data",
    "follower.commands.sim",
    "follower.commands.learn",
    "follower.commands.experiments",
    "follower.commands.bench",
)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="follower", description=__doc__.splitlines()[0])  # sub-parsers inherit its class
    parser.add_argument("--version", action="version", version=f"follower {_version()}")
    loud = parser.add_mutually_exclusive_group()
    loud.add_argument("-v", "--verbose", action="count", default=0,
                      help="more log lines: -v informational, -vv debugging (`run` logs informational already)")
    loud.add_argument("-q", "--quiet", action="store_true", help="errors only: no warnings, no progress lines")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def log_level(verbose: int, quiet: bool) -> int:
    """The level -v / -q ask for: WARNING by default."""
    return logging.ERROR if quiet else {0: logging.WARNING, 1: logging.INFO}.get(verbose, logging.DEBUG)


class _Stderr(logging.StreamHandler):
    """A handler on whatever sys.stderr is when a line is written (a test's capture too)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def setup_logging(verbose: int = 0, quiet: bool = False, root: bool = True) -> None:
    """Progress lines (follower.progress) on stderr as they are, unless -q; with `root`, every other
    log line on stderr at the level -v / -q ask for (not where logging is set up already: a test
    runner's; `follower run` sets up its own, in the journal's format)."""
    progress = logging.getLogger("follower.progress")
    progress.handlers[:] = [_Stderr()]
    progress.handlers[0].setFormatter(logging.Formatter("%(message)s"))
    progress.propagate = False
    progress.setLevel(logging.ERROR if quiet else logging.INFO)
    if root and not logging.getLogger().handlers:
        logging.basicConfig(level=log_level(verbose, quiet), format="%(levelname)s %(name)s: %(message)s")


def _version() -> str:
    from follower import __version__

    return __version__


def main(argv: list[str] | None = None) -> int:
    """Bad arguments: one line and exit 2 (follower.commands.args). An exception no handler expected:
    one line and exit 1, not a traceback (FOLLOWER_TRACEBACK=1 shows it, for a bug report)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # a usage error (2), --help or --version (0): returned, as every other outcome
        return exc.code if isinstance(exc.code, int) else 2
    setup_logging(args.verbose, args.quiet, root=args.command != "run")
    try:
        args.argv = list(sys.argv[1:] if argv is None else argv)  # for outputs that record their command
        refused = check_outputs(parser, args)
        if refused:
            print(refused, file=sys.stderr)
            return 2
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if isinstance(exc, BrokenPipeError) and _reader_gone():
            return 0  # `follower console watch | head`: the reader had enough, as for any Unix filter
        if _is_interrupt(exc):
            print("interrupted", file=sys.stderr)
            return 130
        if os.environ.get("FOLLOWER_TRACEBACK"):
            raise
        detail = " ".join(str(exc).split()) or "no message"
        print(f"error: {detail} ({type(exc).__name__}; FOLLOWER_TRACEBACK=1 shows where)", file=sys.stderr)
        return 1


def _reader_gone() -> bool:
    """True if stdout is a pipe whose reader has closed it (poll says POLLERR on its write end); stdout
    then goes to /dev/null, so that the interpreter's last flush does not print a second error."""
    import select

    try:
        fd = sys.stdout.fileno()
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        gone = any(events & select.POLLERR for _, events in poller.poll(0))
    except (OSError, ValueError):  # no real stdout (a test's capture)
        return False
    if gone:
        os.dup2(os.open(os.devnull, os.O_WRONLY), fd)
    return gone  # else the broken pipe was another one (a socket): a real error


def _is_interrupt(exc: Exception) -> bool:
    """Ctrl-C (or SIGTERM where a command turns it into one) that arrived while ctypes was converting a
    call's arguments (MuJoCo's and OpenGL's bindings) comes wrapped: "argument 1: KeyboardInterrupt"."""
    import ctypes

    return isinstance(exc, ctypes.ArgumentError) and "KeyboardInterrupt" in str(exc)


if __name__ == "__main__":
    sys.exit(main())
