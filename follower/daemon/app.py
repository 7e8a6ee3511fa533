"""Wires a Daemon to its console, flight log and systemd, for `follower run` and `follower demo`.

The console is served between ticks on the loop's own thread (ConsoleServer.poll never blocks), so
operator commands touch the runtime without locks and take effect on the next tick.
"""

from __future__ import annotations

import asyncio
import logging
import signal

from follower.config import Config
from follower.daemon.console import ConsoleServer
from follower.daemon.runtime import Daemon

log = logging.getLogger("follower.daemon")


def handle_request(daemon: Daemon, request: dict) -> dict:
    """The console's handler: one validated request -> reply (see follower.daemon.console)."""
    cmd = request["cmd"]
    if cmd == "status":
        return daemon.status()
    if cmd == "policies":
        return {"policies": sorted(daemon.policies), "active": daemon.active}
    if cmd == "use":
        ok, message = daemon.use(request["policy"])
    elif cmd == "set":
        ok, message = daemon.set_param(request["param"], request["value"])
    elif cmd == "vehicle":
        ok, message = daemon.vehicle(request["action"])
    else:  # engage, hold, land, release: the console has validated the name
        ok, message = daemon.request(cmd)
    return {"ok": ok, "message": message}


class Services:
    """Called by the daemon after every tick: console requests, 10 Hz status, systemd status."""

    def __init__(self, daemon: Daemon, console: ConsoleServer | None, notifier=None):
        self.daemon = daemon
        self.console = console
        self.notifier = notifier
        self._state = None

    def __call__(self, record) -> None:
        if self.console is not None:
            self.console.poll()
            self.console.publish_if_due(record.time, self.daemon.status)
        if self.notifier is not None and record.state != self._state:
            self._state = record.state
            self.notifier.status(f"{record.state}: {record.reason} (policy {record.policy})")


async def run_daemon(daemon: Daemon, config: Config, *, notifier=None, duration: float | None = None,
                     handle_signals: bool = True, console: ConsoleServer | None = None):
    """Run until SIGTERM/SIGINT (or `duration`): hover, flush the log, and return the stats."""
    own_console = console is None
    console = console or ConsoleServer(config.console, lambda req: handle_request(daemon, req))
    services = Services(daemon, console, notifier)
    user_hook = daemon.on_tick

    def on_tick(record):
        services(record)
        if user_hook is not None:
            user_hook(record)

    daemon.on_tick = on_tick
    loop = asyncio.get_running_loop()
    if handle_signals:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, daemon.stop)
    log.info("console on %s, status on %s", console.command_endpoint, console.status_endpoint)
    if notifier is not None:
        notifier.ready()
    try:
        return await daemon.run(duration=duration)
    finally:
        if notifier is not None:
            notifier.stopping()
        if handle_signals:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
        if own_console:
            console.close()

