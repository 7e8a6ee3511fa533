"""The composition root: the one place where a daemon is put together from its config.

`build(config, clock, devices=None, ...)` makes the daemon's parts, in this order:

- the policies: the config's [policies], loaded and warmed up (follower.policy.registry), or given;
- the camera and the link: the config's kinds (follower.video, follower.links), the in-process
  simulated pair for kind "sim" (follower.sim.devices, with the SimFlight they share), or given
  (`devices`: a test double, a world of an experiment's own);
- the runtime (follower.daemon.runtime.Daemon) with its supervisor and fence;
- its outlets: the flight log (a new file in log.dir, a path, or one given) and the live view;
- the console with its services (follower.daemon.app), where asked for.

`follower run`, `follower demo`, the closed-loop experiments (follower.experiments.closed_loop), the
benches that fly a daemon in process and follower.testing all build theirs here. A part that cannot
be built is a BuildError naming it; what was built before it is undone (no empty flight log is left).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from follower.config import Config
from follower.core.io import FrameSource, Link
from follower.daemon.runtime import Daemon, Stats


class BuildError(Exception):
    """A part that could not be built. `part` names it: "policies", "devices", "flight log", "live view"
    or "console"; str() says why in one line."""

    def __init__(self, part: str, message: str) -> None:
        super().__init__(message)
        self.part = part


@dataclass
class Devices:
    """The daemon's camera and vehicle link; `world` is the simulated flight they share (follower.sim.
    flight.SimFlight) where they are simulated in process, else None."""

    camera: FrameSource
    link: Link
    world: Any = None


@dataclass
class Parts:
    """What build() made. `run()` flies it as `follower run` does (console, status, sd_notify, signals);
    `daemon.fly()` / `daemon.run()` fly the bare daemon."""

    config: Config
    daemon: Daemon
    devices: Devices
    flight_log: Any = None  # follower.daemon.flightlog.FlightLog
    live: Any = None  # follower.daemon.live.LiveView
    console: Any = None  # follower.daemon.console.ConsoleServer
    services: Any = None  # follower.daemon.app.Services
    notifier: Any = None
    _console_closed: bool = False

    async def run(self, duration: float | None = None, *, handle_signals: bool = True) -> Stats:
        """Until SIGTERM/SIGINT/SIGHUP/SIGQUIT (or `duration`): follower.daemon.app.run_daemon."""
        from follower.daemon.app import run_daemon

        try:
            return await run_daemon(self.daemon, self.config, notifier=self.notifier, duration=duration,
                                    handle_signals=handle_signals, console=self.console, services=self.services)
        finally:
            self.close()

    def close(self) -> None:
        """Close the console, once (the daemon closes its devices and outlets when its run ends)."""
        if self.console is not None and not self._console_closed:
            self._console_closed = True
            self.console.close()

    def abandon(self) -> None:
        """Undo a start that failed: the console closed, a flight log with no tick removed, the live
        view stopped. Never raises."""
        try:
            self.close()
        except Exception:  # noqa: BLE001 - closing a console that failed may fail too
            pass
        _undo(self.flight_log, self.live)


def _undo(flight_log, live) -> None:
    if flight_log is not None and flight_log.ticks == 0:
        flight_log.discard()
    if live is not None:
        live.abandon()


def mixed_kinds(config: Config) -> str | None:
    """Why the config's camera and link cannot fly together (one simulated, one not), None if they can."""
    if (config.video.kind == "sim") != (config.link.kind == "sim"):
        return (f"the simulated camera and the simulated link fly one simulated world: video kind "
                f"{config.video.kind!r} with link kind {config.link.kind!r} cannot be mixed")
    return None


def open_devices(config: Config, clock, seed: int = 0, renderer=None, standoff: float | None = None) -> Devices:
    """The camera and the link a config names: the in-process simulated pair (world `seed`, drawn with
    `renderer` where given, the drone starting `standoff` in front of the user), or the real adapters
    (not connected yet: the daemon runs their run())."""
    if config.link.kind == "sim":
        from follower.sim.devices import simulated_world

        world, camera, link = simulated_world(seed, clock, renderer, standoff=standoff)
        return Devices(camera, link, world)
    from follower.links import open_link
    from follower.video import open_camera

    return Devices(open_camera(config.video, clock), open_link(config.link, clock))


def load_policies(config: Config) -> dict:
    """The config's policies, loaded and warmed up (each within policies.warmup_timeout_s)."""
    from follower.policy.registry import load_policies as load

    return load(config.policies.dir, config.policies.load, warmup_timeout_s=config.policies.warmup_timeout_s)


def _open_flight_log(config: Config, flight_log, metadata: dict | None):
    """None, True (a new file in log.dir), a path, or a FlightLog (used as it is)."""
    from follower.daemon.flightlog import FlightLog, flight_path

    if flight_log is None or flight_log is False:
        return None
    opened = None
    try:
        if flight_log is True or isinstance(flight_log, (str, Path)):
            path = flight_path(config.log.dir) if flight_log is True else Path(flight_log)
            flight_log = opened = FlightLog(path, frames=config.log.frames)
        for name, values in (metadata or {}).items():
            flight_log.add_metadata(name, values)
    except OSError as exc:  # FlightLog removes a file it could not start
        if opened is not None:
            opened.discard()
        raise BuildError("flight log", f"log.dir {config.log.dir}: cannot write flight logs there: "
                                       f"{exc.strerror or exc}") from exc
    return flight_log


def build(config: Config, clock, devices: Devices | None = None, *, policies: dict | None = None, seed: int = 0,
          renderer=None, flight_log=None, metadata: dict | None = None, live: bool | None = None,
          console: bool = False, notifier=None, on_tick=None) -> Parts:
    """The daemon's parts for `config` on `clock` (see the module docstring).

    devices: None for the config's own (`seed`, `renderer`: the simulated world's); policies: None for
    the config's own, else {name: Policy}; flight_log: None (no log), True (a new file in log.dir), a
    path, or a FlightLog, with `metadata` ({record name: {key: value}}) added to it; live: None as the
    config's live.enabled says, else on or off; console: bind the config's console, answered by the
    services (follower.daemon.app.Services, with `notifier`); on_tick: called with each TickRecord."""
    from follower.core.plugins import PluginError
    from follower.policy.base import PolicyError
    from follower.policy.onnx import ModelError

    if devices is None and (mixed := mixed_kinds(config)):
        raise BuildError("devices", mixed)
    if policies is None:
        try:
            policies = load_policies(config)
        except (PolicyError, ModelError) as exc:
            raise BuildError("policies", str(exc)) from exc
    if devices is None:
        try:
            devices = open_devices(config, clock, seed, renderer)
        except (PluginError, ValueError, OSError) as exc:
            raise BuildError("devices", str(exc)) from exc
    log = _open_flight_log(config, flight_log, metadata)
    view = None
    try:
        if live if live is not None else config.live.enabled:
            from follower.daemon.live import LiveView

            view = LiveView(config.live)
        daemon = Daemon(config, devices.camera, devices.link, policies, clock, flight_log=log, live=view,
                        notifier=notifier, on_tick=on_tick)
    except OSError as exc:  # the live view's port is taken
        _undo(log, view)
        raise BuildError("live view", str(exc)) from exc
    except BaseException:
        _undo(log, view)
        raise
    parts = Parts(config, daemon, devices, log, view, notifier=notifier)
    if console:
        _add_console(parts)
    return parts


def _add_console(parts: Parts) -> None:
    from follower.daemon.app import Services
    from follower.daemon.console import ConsoleServer

    parts.services = Services(parts.daemon, None, parts.notifier)
    try:
        parts.console = parts.services.console = ConsoleServer(parts.config.console, parts.services.handle)
    except OSError as exc:  # e.g. the console's port is taken
        parts.abandon()
        raise BuildError("console", str(exc)) from exc
    except BaseException:
        parts.abandon()
        raise
