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
    from follower.config import ConfigError, find_config, load_config, no_config_message
    from follower.daemon.app import run_daemon
    from follower.daemon.clock import MonotonicClock
    from follower.daemon.flightlog import FlightLog, flight_path
    from follower.daemon.notify import Notifier
    from follower.daemon.provenance import flight_metadata
    from follower.daemon.runtime import Daemon
    from follower.core.plugins import PluginError
    from follower.policy.base import PolicyError
    from follower.policy.onnx import ModelError
    from follower.policy.registry import load_policies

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
    if (config.video.kind == "sim") != (config.link.kind == "sim"):
        return fail(f"{args.config}: the simulated camera and the simulated link fly one simulated world: "
                    f"video kind {config.video.kind!r} with link kind {config.link.kind!r} cannot be mixed")
    try:
        policies = load_policies(config.policies.dir, config.policies.load,
                                 warmup_timeout_s=config.policies.warmup_timeout_s)
    except (PolicyError, ModelError) as exc:
        return fail(str(exc))

    clock = MonotonicClock()
    try:
        camera, link = open_devices(config, clock, args.seed)
    except (PluginError, ValueError, OSError) as exc:
        return fail(f"{args.config}: {exc}")
    try:
        path = flight_path(config.log.dir)
        flight_log = FlightLog(path, frames=config.log.frames)
        for name, values in flight_metadata(args.config, config, getattr(args, "argv", [])).items():
            flight_log.add_metadata(name, values)
    except OSError as exc:  # FlightLog removes a file it could not start
        return fail(f"{args.config}: log.dir {config.log.dir}: cannot write flight logs there: {exc.strerror or exc}")
    live = None
    try:
        if args.live or config.live.enabled:
            from follower.daemon.live import LiveView

            live = LiveView(config.live)
        notifier = Notifier.from_env()
        daemon = Daemon(config, camera, link, policies, clock, flight_log=flight_log, live=live, notifier=notifier)
        logging.getLogger("follower").info("flight log %s", path)
        stats = asyncio.run(run_daemon(daemon, config, notifier=notifier, duration=args.duration))
    except OSError as exc:  # e.g. the console's or the live view's port is taken
        if flight_log.ticks == 0:
            flight_log.discard()  # a failed start leaves no empty flight log behind
        if live is not None:
            live.abandon()
        return fail(f"cannot start: {exc}")
    logging.getLogger("follower").info("stopped after %d ticks, %d deadline misses", stats.ticks, stats.deadline_misses)
    return 0


def open_devices(config, clock, seed: int):
    """The camera and the link a config names: the in-process simulated pair, or real adapters."""
    if config.link.kind == "sim":
        from follower.sim.devices import simulated_world

        _, camera, link = simulated_world(seed, clock)
        return camera, link
    from follower.links import open_link
    from follower.video import open_camera

    return open_camera(config.video, clock), open_link(config.link, clock)
