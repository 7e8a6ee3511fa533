"""What `follower config check` verifies beyond the config's own validity: everything the daemon needs
at start, so that a config that passes starts and one that would not is refused before systemd loops on
it. Each problem is one line naming the file, folder or port (problems(config)).

- files: the policies (their manifests, ONNX files, checksums and graphs, as the daemon loads them),
  the SDP file of a [video] kind "sdp" (unless the Bebop link writes it on connect), CURVE key files;
- folders: the flight log's can be created and written, the one the Bebop link writes its SDP in;
- ports, bound and let go at once: the MAVLink udpin port, the console's TCP endpoints, the live view
  (when enabled), the Bebop's d2c port, its video ports (RTP, RTCP) and the external pose feed.

A port is only free at the moment it is tried: another process may take it before the daemon starts.
"""

from __future__ import annotations

import errno
import os
import socket
from pathlib import Path
from urllib.parse import urlparse


def problems(config, live: bool | None = None, bind: bool = True) -> list[str]:
    """One line per thing the daemon would fail on at start; [] if none. `live`: as `follower run
    --live` (default: the config's [live] enabled); `bind` False: the ports are not tried."""
    found = _policy_problems(config) + _file_problems(config)
    found += [p for p in (_log_dir_problem(config),) if p]
    if bind:
        found += [p for where, kind, host, port in ports(config, live) if (p := _bind_problem(where, kind, host, port))]
    return found


def _policy_problems(config) -> list[str]:
    from follower.policy.base import PolicyError
    from follower.policy.onnx import ModelError
    from follower.policy.registry import load_policy

    folder = Path(config.policies.dir)
    if not folder.is_dir():
        return [f"policies.dir {folder}: no such directory"]
    out = []
    for name in config.policies.load:
        try:
            load_policy(folder / name)  # what `follower run` loads (less the warm-up)
        except (PolicyError, ModelError) as exc:
            out.append(f"policies.load {name!r}: {exc}")
    return out


def _readable(path: Path, key: str, *, folder: bool = False) -> str | None:
    what = "directory" if folder else "file"
    if not (path.is_dir() if folder else path.is_file()):
        return f"{key} {path}: no such {what}"
    if not os.access(path, os.R_OK | (os.X_OK if folder else 0)):
        return f"{key} {path}: cannot read: permission denied"
    return None


def _file_problems(config) -> list[str]:
    video, link, console = config.video, config.link, config.console
    checks = []
    written_by_link = getattr(link, "sdp_path", None)
    if video.kind == "sdp":
        if written_by_link is not None and Path(written_by_link) == Path(video.url):
            checks.append(_writable_folder(Path(video.url).parent, "link.sdp_path"))
        else:
            checks.append(_readable(Path(video.url), "video.url"))
    elif written_by_link is not None:
        checks.append(_writable_folder(Path(written_by_link).parent, "link.sdp_path"))
    if console.curve_secret_key is not None:
        checks.append(_readable(Path(console.curve_secret_key), "console.curve_secret_key"))
    if console.curve_authorized_keys is not None:
        checks.append(_readable(Path(console.curve_authorized_keys), "console.curve_authorized_keys", folder=True))
    return [c for c in checks if c]


def _writable_folder(folder: Path, key: str) -> str | None:
    if not folder.is_dir():
        return f"{key}: folder {folder}: no such directory"
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"{key}: folder {folder}: cannot write: permission denied"
    return None


def _log_dir_problem(config) -> str | None:
    from follower.daemon.flightlog import log_dir_problem

    problem = log_dir_problem(config.log.dir)
    return f"log.dir {config.log.dir}: {problem}" if problem else None


def ports(config, live: bool | None = None) -> list[tuple[str, str, str, int]]:
    """(config key, "tcp" or "udp", host, port) of every port the daemon binds at start."""
    out = []
    for key in ("command", "status"):
        endpoint = getattr(config.console, key)
        parsed = urlparse(endpoint)
        if parsed.scheme == "tcp" and not endpoint.endswith(":*"):
            out.append((f"console.{key} {endpoint}", "tcp", parsed.hostname or "", parsed.port))
    if live if live is not None else config.live.enabled:
        out.append((f"live {config.live.host}:{config.live.port}", "tcp", config.live.host, config.live.port))
    link = config.link
    if link.kind == "mavlink":
        kind, _, rest = link.address.partition(":")
        if kind in ("udpin", "udp"):
            host, _, port = rest.rpartition(":")
            if port.isdigit():
                out.append((f"link.address {link.address}", "udp", host, int(port)))
    elif link.kind == "bebop":
        out.append((f"link.d2c_port {link.d2c_port}", "udp", "", link.d2c_port))
        out.append((f"link.stream_port {link.stream_port}", "udp", "", link.stream_port))
        out.append((f"link.stream_control_port {link.stream_control_port}", "udp", "", link.stream_control_port))
        if link.pose_feed:
            host, _, port = link.pose_feed.rpartition(":")
            out.append((f"link.pose_feed {link.pose_feed}", "udp", host, int(port)))
    return out


def _bind_problem(where: str, kind: str, host: str, port: int) -> str | None:
    """None if (host, port) can be bound now. TCP as the daemon's servers bind (SO_REUSEADDR, so a port
    in TIME_WAIT counts as free); UDP without it, as the links bind."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM)
    try:
        if kind == "tcp":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host.strip("[]"), port))
    except OSError as exc:
        why = "in use" if exc.errno == errno.EADDRINUSE else (exc.strerror or str(exc))
        return f"{where}: cannot bind {kind.upper()} {host or '*'}:{port}: {why}"
    finally:
        sock.close()
    return None
