"""Who may command the daemon on this host: the console's default ipc:// sockets are the daemon's user's
and group's only (follower.daemon.console.runtime_dir, SOCKET_MODE), and TCP on loopback, which every
local user reaches, needs CURVE keys or an explicit opt-in.

The other user is `nobody`, in a forked child that drops to its uid (and, for the group case, keeps
the daemon's gid as a supplementary group) and then speaks through the same ConsoleClient. A fork, not
a fresh interpreter: this machine's Python lives under /root, which nobody may not enter."""

from __future__ import annotations

import contextlib
import os
import select
import shutil
import socket
import stat
import tempfile
import threading
from pathlib import Path

import pytest

from follower.cli import main
from follower.config import ConfigError, ConsoleSection, parse_config
from follower.daemon.console import (
    COMMAND_SOCKET,
    SOCKET_MODE,
    ConsoleClient,
    ConsoleServer,
    ConsoleTimeout,
    default_endpoints,
    find_endpoints,
    runtime_dir,
    socket_path,
)

pytestmark = pytest.mark.timeout(30)

NOBODY = 65534
needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="running a client as another user (nobody) needs root")


class Recorder:
    def __init__(self):
        self.calls: list[dict] = []

    def __call__(self, request: dict) -> dict:
        self.calls.append(request)
        return {"message": f"did {request['cmd']}"}


@contextlib.contextmanager
def serving(config: ConsoleSection):
    handler = Recorder()
    server = ConsoleServer(config, handler)
    stop = threading.Event()

    def poll():
        while not stop.is_set():
            server.poll(timeout_ms=20)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    try:
        yield server, handler
    finally:
        stop.set()
        thread.join(5)
        server.close()


@pytest.fixture
def runtime(monkeypatch):
    """A runtime directory as systemd makes it (RuntimeDirectory=), short enough for a unix socket path.
    0755 here, so that the socket file's own mode is what keeps others out."""
    folder = Path(tempfile.mkdtemp(prefix="fw-"))
    folder.chmod(0o755)
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(folder))
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


def request_as(uid: int, groups: list[int], endpoint: str, request: dict, timeout: float = 1.0) -> str:
    """Send one request from a forked child running as uid (gid nobody's, supplementary `groups`):
    "ok" (a reply came, ok true), "refused: ..." (a reply, ok false), "timeout" (no reply) or "error: ..."."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 0
        try:
            os.close(read_end)
            os.setgroups(groups)
            os.setgid(NOBODY)
            os.setuid(uid)
            try:
                with ConsoleClient(endpoint, timeout=timeout) as client:
                    reply = client.request(request)
                outcome = "ok" if reply.get("ok") else f"refused: {reply.get('error')}"
            except ConsoleTimeout as exc:
                outcome = f"timeout: {exc}"
            except Exception as exc:  # noqa: BLE001 - reported to the parent, which asserts
                outcome = f"error: {type(exc).__name__}: {exc}"
            os.write(write_end, outcome.encode()[:500])
        finally:
            os._exit(code)
    os.close(write_end)
    try:
        assert select.select([read_end], [], [], timeout + 10)[0], "the client child did not answer"
        outcome = os.read(read_end, 500).decode()
    finally:
        os.close(read_end)
        os.waitpid(pid, 0)
    return outcome


@needs_root
def test_another_user_cannot_send_any_command_but_the_daemons_user_and_group_can(runtime):
    with serving(ConsoleSection()) as (server, handler):
        assert server.command_endpoint == f"ipc://{runtime / COMMAND_SOCKET}"
        mode = os.stat(socket_path(server.command_endpoint)).st_mode
        assert stat.S_ISSOCK(mode) and stat.S_IMODE(mode) == SOCKET_MODE
        assert stat.S_IMODE(os.stat(socket_path(server.status_endpoint)).st_mode) == SOCKET_MODE
        for request in ({"cmd": "status"}, {"cmd": "use", "policy": "a3"}, {"cmd": "engage"},
                        {"cmd": "vehicle", "action": "arm"}, {"cmd": "vehicle", "action": "takeoff"}):
            outcome = request_as(NOBODY, [], server.command_endpoint, request, timeout=0.5)
            assert outcome.startswith("timeout") and "permission denied" in outcome, (request, outcome)
        runtime.chmod(0o750)  # as systemd's RuntimeDirectoryMode: the folder is closed to nobody as well
        outcome = request_as(NOBODY, [], server.command_endpoint, {"cmd": "engage"}, timeout=0.5)
        assert outcome.startswith("timeout") and "permission denied" in outcome, outcome
        assert handler.calls == []  # nothing nobody sent reached the daemon
        # The daemon's group (the socket's group, root's here) may, and so may its own user.
        daemon_gid = os.stat(socket_path(server.command_endpoint)).st_gid
        assert request_as(NOBODY, [daemon_gid], server.command_endpoint, {"cmd": "engage"}) == "ok"
        with ConsoleClient(server.command_endpoint, timeout=2.0) as client:
            assert client.request({"cmd": "status"})["ok"]
        assert handler.calls == [{"cmd": "engage"}, {"cmd": "status"}]


def test_the_cli_finds_the_default_endpoint_without_a_config(runtime, tmp_path, capsys):
    with serving(ConsoleSection()) as (_, handler):
        assert main(["console", "engage"]) == 0
        config = tmp_path / "f.toml"
        config.write_text("[daemon]\nrate_hz = 30\n")  # no [console]: the same default
        assert main(["console", "hold", "--config", str(config)]) == 0
    assert handler.calls == [{"cmd": "engage"}, {"cmd": "hold"}]


def test_tcp_on_loopback_needs_keys_or_the_explicit_opt_in():
    for endpoint in ("tcp://127.0.0.1:5555", "tcp://localhost:5555", "ipc://@follower"):
        with pytest.raises(ConfigError, match="every local user can reach.*unauthenticated_loopback"):
            parse_config({"console": {"command": endpoint}})
        with pytest.raises(ConfigError, match="unauthenticated_loopback"):
            parse_config({"console": {"status": endpoint}})
        allowed = parse_config({"console": {"command": endpoint, "unauthenticated_loopback": True}})
        assert allowed.console.command == endpoint
    assert parse_config({"console": {"command": "ipc:///run/x/c.sock"}}).console.command == "ipc:///run/x/c.sock"
    assert parse_config({}).console.command is None  # the default: ipc:// in the runtime directory


def test_the_private_runtime_directory_is_made_0700_and_someone_elses_is_refused(tmp_path):
    env = {"XDG_RUNTIME_DIR": str(tmp_path)}
    folder = runtime_dir(env)
    assert folder == tmp_path / "follower" and stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert default_endpoints(env)[0] == f"ipc://{folder / COMMAND_SOCKET}"
    folder.chmod(0o777)  # anyone could have put a socket of theirs in it
    with pytest.raises(OSError, match="only it can write"):
        runtime_dir(env)
    folder.rmdir()
    folder.symlink_to(tmp_path)
    with pytest.raises(OSError, match="only it can write"):
        runtime_dir(env)
    assert runtime_dir({"RUNTIME_DIRECTORY": "/run/follower"}) == Path("/run/follower")


def test_a_second_daemon_does_not_take_the_first_ones_socket(runtime):
    with serving(ConsoleSection()) as (server, _):
        with pytest.raises(OSError, match="another process listens there"):
            ConsoleServer(ConsoleSection(), Recorder())
        with ConsoleClient(server.command_endpoint, timeout=2.0) as client:
            assert client.request({"cmd": "status"})["ok"]  # the first one still answers
    # A leftover socket file (a daemon that was killed) is replaced.
    leftover = socket.socket(socket.AF_UNIX)
    leftover.bind(str(runtime / COMMAND_SOCKET))
    leftover.close()
    with serving(ConsoleSection()) as (server, _):
        assert find_endpoints()[0] == server.command_endpoint
        with ConsoleClient(server.command_endpoint, timeout=2.0) as client:
            assert client.request({"cmd": "status"})["ok"]
