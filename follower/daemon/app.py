"""Runs a Daemon with its console, status and systemd, for `follower run` and `follower demo` (the parts
are built by follower.compose.build).

The console is served between ticks on the loop's own thread (ConsoleServer.poll never blocks), so
operator commands touch the runtime without locks and take effect on the next tick.

Nothing outside the tick can end it: Services catches every exception of the console, of status
publishing and of sd_notify, logs it (the first few with a traceback, then every 100th) and counts
it per service in `Services.errors` (in the status as "service_errors"); the tick goes on.
SIGTERM, SIGINT, SIGHUP and SIGQUIT all end the daemon the same way: hover if flying, flush the
log, return.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import signal
from collections import Counter

from follower.config import Config
from follower.daemon.console import ConsoleServer
from follower.daemon.runtime import Daemon

log = logging.getLogger("follower.daemon")

# Each ends the daemon as SIGTERM does. SIGHUP (the terminal closed, or `systemctl kill -s HUP`)
# does not reload the config: a restart does, passive again. SIGQUIT would otherwise dump core
# without hovering.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT)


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
    if not ok:  # a refusal is an error reply: `follower console` prints its "error" as the one sentence
        return {"ok": False, "error": message, "message": message}
    return {"ok": ok, "message": message}


class Services:
    """Called by the daemon after every tick: console requests, 10 Hz status, systemd status.

    Never raises: each service's failure is logged and counted in `errors` (by service name)."""

    def __init__(self, daemon: Daemon, console: ConsoleServer | None, notifier=None):
        self.daemon = daemon
        self.console = console
        self.notifier = notifier
        self._state = None
        self.errors: Counter[str] = Counter()

    def status(self) -> dict:
        """The daemon's status plus the errors caught here and in the console."""
        status = self.daemon.status()
        errors = dict(self.errors)
        if self.console is not None and getattr(self.console, "errors", 0):
            errors["console_requests"] = self.console.errors
        status["service_errors"] = errors
        return status

    def handle(self, request: dict) -> dict:
        """The console's handler: `status` with the errors counted here, the rest by handle_request."""
        if request["cmd"] == "status":
            return self.status()
        return handle_request(self.daemon, request)

    def _failed(self, service: str) -> None:
        self.errors[service] += 1
        n = self.errors[service]
        if n <= 5:
            log.exception("%s failed (%d so far); the tick goes on", service, n)
        elif n % 100 == 0:
            log.error("%s failed (%d so far); the tick goes on", service, n)

    def __call__(self, record) -> None:
        if self.console is not None:
            try:
                self.console.poll()
            except Exception:  # noqa: BLE001 - poll() catches its own; this is the backstop
                self._failed("console")
            try:
                self.console.publish_if_due(record.time, self.status)
            except Exception:  # noqa: BLE001
                self._failed("status")
        if self.notifier is not None and record.state != self._state:
            try:
                self._state = record.state
                self.notifier.status(f"{record.state}: {record.reason} (policy {record.policy})")
            except Exception:  # noqa: BLE001
                self._failed("sd_notify")


def freeze_startup_heap() -> int:
    """Move everything allocated so far (modules, config, policies and their ONNX sessions) out of the
    garbage collector's reach, and return how many objects that was. A full collection otherwise walks
    all of it from the loop's thread, holding the interpreter for tens of milliseconds, longer than an
    inference's deadline on a busy machine (bench/loop.py --no-freeze measures it; BENCHMARKS.md). What the
    flight allocates is still collected; reference counting frees the frozen objects as before."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


async def run_daemon(daemon: Daemon, config: Config, *, notifier=None, duration: float | None = None,
                     handle_signals: bool = True, console: ConsoleServer | None = None,
                     services: Services | None = None):
    """Run until SIGTERM/SIGINT/SIGHUP/SIGQUIT (or `duration`): hover, flush the log, and return the stats.

    `console` (default: one bound to config.console, answered by the services) and `services`
    (default: new ones) may be given, to bind elsewhere or to read the services' error counts."""
    own_console = console is None
    services = services or Services(daemon, None, notifier)
    if services.notifier is None:
        services.notifier = notifier
    console = console or ConsoleServer(config.console, services.handle)
    services.console = console
    user_hook = daemon.on_tick

    def on_tick(record):
        services(record)
        if user_hook is not None:
            user_hook(record)

    daemon.on_tick = on_tick
    loop = asyncio.get_running_loop()
    if handle_signals:
        for sig in STOP_SIGNALS:
            loop.add_signal_handler(sig, daemon.stop)
    log.info("console on %s, status on %s", console.command_endpoint, console.status_endpoint)
    log.debug("%d objects frozen out of the garbage collector", freeze_startup_heap())
    if notifier is not None:
        _quietly(notifier.ready)
    try:
        return await daemon.run(duration=duration)
    finally:
        if notifier is not None:
            _quietly(notifier.stopping)
        if handle_signals:
            for sig in STOP_SIGNALS:
                loop.remove_signal_handler(sig)
        if own_console:
            console.close()


def _quietly(call) -> None:
    try:
        call()
    except Exception:  # noqa: BLE001 - sd_notify must never stop a start or a stop
        log.exception("sd_notify failed")
