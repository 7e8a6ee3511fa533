"""`follower run --config FILE`: the control daemon (what systemd starts).

Starts PASSIVE: it sends nothing that moves the vehicle until an operator engages it through the
console (`follower console engage`). SIGTERM or SIGINT: hover if flying, flush the log, exit 0.
"""

from __future__ import annotations

import asyncio
import logging
import sys

from follower.commands.args import SEED, InputFile, seconds


def register(sub) -> None:
    p = sub.add_parser("run", help="run the control daemon (starts passive; engage from the console)")
    p.add_argument("--config", type=InputFile(),
                   help="TOML configuration (examples: follower/shipped/configs); default: "
                        "$XDG_CONFIG_HOME/follower/follower.toml, else /etc/follower/follower.toml")
    p.add_argument("--duration", type=seconds(0, 1e7), default=None, help="stop after this many seconds (tests)")
    p.add_argument("--seed", type=SEED, default=0, help="simulated world seed (video and link kind 'sim')")
    p.add_argument("--log-level", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="default INFO (the journal's transitions and warnings); follower -q: ERROR, -vv: DEBUG")
    p.add_argument("--live", action="store_true", help="stream the live view to Foxglove (as [live] enabled = true)")
    p.set_defaults(handler=run)


def fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def run(args) -> int:
    from follower.compose import BuildError, build, mixed_kinds
    from follower.config import ConfigError, find_config, load_config, no_config_message
    from follower.daemon.clock import MonotonicClock
    from follower.daemon.notify import Notifier
    from follower.daemon.provenance import flight_metadata

    args.config = find_config(args.config)
    if args.config is None:
        return fail(no_config_message())
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        return fail(str(exc))
    if config.video.kind != "sim":  # FFmpeg and OpenCV decode it: their messages become log lines
        from follower.video.native_log import route_native_stderr

        route_native_stderr()  # before the handlers below, which then write to the real stderr
    quiet, verbose = getattr(args, "quiet", False), getattr(args, "verbose", 0)
    level = args.log_level or ("ERROR" if quiet else "DEBUG" if verbose > 1 else "INFO")
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if mixed := mixed_kinds(config):
        return fail(f"{args.config}: {mixed}")

    try:
        parts = build(config, MonotonicClock(), seed=args.seed, flight_log=True,
                      metadata=flight_metadata(args.config, config, getattr(args, "argv", [])),
                      live=True if args.live else None, console=True, notifier=Notifier.from_env())
    except BuildError as exc:
        if exc.part == "policies":
            return fail(str(exc))
        if exc.part in ("devices", "flight log"):
            return fail(f"{args.config}: {exc}")
        return fail(f"cannot start: {exc}")  # e.g. the console's or the live view's port is taken
    logging.getLogger("follower").info("flight log %s", parts.flight_log.path)
    try:
        stats = asyncio.run(parts.run(duration=args.duration))
    except OSError as exc:
        parts.abandon()  # a failed start leaves no empty flight log behind
        return fail(f"cannot start: {exc}")
    logging.getLogger("follower").info("stopped after %d ticks, %d deadline misses", stats.ticks, stats.deadline_misses)
    return 0
