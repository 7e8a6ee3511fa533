"""sd_notify messages received on real unix datagram sockets (a path and the abstract namespace)."""

from __future__ import annotations

import logging
import os
import socket
import tempfile
import uuid

import pytest

from follower.daemon.notify import Notifier, watchdog_interval

pytestmark = pytest.mark.timeout(20)


@pytest.fixture
def path_socket():
    # A short directory: unix socket paths are limited to 107 bytes.
    d = tempfile.mkdtemp(prefix="fn-")
    path = os.path.join(d, "notify")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(2.0)
    yield path, s
    s.close()
    os.unlink(path)
    os.rmdir(d)


@pytest.fixture
def abstract_socket():
    name = f"follower-test-{uuid.uuid4().hex}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    yield "@" + name, s
    s.close()


def received(s: socket.socket) -> str:
    return s.recv(4096).decode()


def test_messages_on_a_path_socket(path_socket):
    path, s = path_socket
    with Notifier.from_env({"NOTIFY_SOCKET": path}) as n:
        assert n.enabled
        assert n.ready()
        assert received(s) == "READY=1"
        assert n.status("engaged, policy a2")
        assert received(s) == "STATUS=engaged, policy a2"
        assert n.watchdog()
        assert received(s) == "WATCHDOG=1"
        assert n.stopping()
        assert received(s) == "STOPPING=1"


def test_messages_on_an_abstract_socket(abstract_socket):
    name, s = abstract_socket
    with Notifier.from_env({"NOTIFY_SOCKET": name}) as n:
        assert n.ready("passive")
        assert received(s) == "READY=1\nSTATUS=passive"
        for _ in range(3):
            n.watchdog()
        assert [received(s) for _ in range(3)] == ["WATCHDOG=1"] * 3
        assert n.stopping("flushing the log")
        assert received(s) == "STOPPING=1\nSTATUS=flushing the log"


def test_a_newline_in_status_cannot_inject_a_field(path_socket):
    path, s = path_socket
    with Notifier(path) as n:
        n.status("ok\nREADY=1")
        assert received(s) == "STATUS=ok READY=1"


def test_unset_is_a_noop():
    n = Notifier.from_env({})
    assert not n.enabled
    assert n.ready() is False and n.status("x") is False and n.watchdog() is False and n.stopping() is False
    assert n.watchdog_interval is None and n.watchdog_period is None
    n.close()


def test_from_env_reads_os_environ(monkeypatch, abstract_socket):
    name, s = abstract_socket
    monkeypatch.setenv("NOTIFY_SOCKET", name)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    with Notifier.from_env() as n:
        assert n.watchdog_interval == 2.0 and n.watchdog_period == 1.0
        n.watchdog()
        assert received(s) == "WATCHDOG=1"


def test_send_to_a_missing_socket_fails_quietly_once(caplog, tmp_path):
    with caplog.at_level(logging.WARNING, logger="follower.daemon.notify"):
        with Notifier(str(tmp_path / "nobody")) as n:
            assert n.ready() is False
            assert n.watchdog() is False
    assert len([r for r in caplog.records if "sd_notify" in r.message]) == 1


@pytest.mark.parametrize(
    "env, expected",
    [
        ({}, None),
        ({"WATCHDOG_USEC": "2000000"}, 2.0),
        ({"WATCHDOG_USEC": "500"}, 0.0005),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "-5"}, None),
        ({"WATCHDOG_USEC": "two"}, None),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "4242"}, 2.0),  # pid=4242 below
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, None),  # another process's watchdog
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "x"}, None),
    ],
)
def test_watchdog_interval(env, expected):
    assert watchdog_interval(env, pid=4242) == expected


def test_a_receiver_that_stops_reading_never_blocks_the_sender(tmp_path):
    """systemd busy or gone: the queue fills, sends fail fast instead of blocking the tick."""
    import time as _time

    path = tmp_path / "full.sock"
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(str(path))
    try:
        n = Notifier(str(path))
        t0 = _time.perf_counter()
        results = [n.watchdog() for _ in range(5000)]  # far more than a datagram queue holds
        assert _time.perf_counter() - t0 < 5.0
        assert results[0] is True and results[-1] is False
        n.close()
    finally:
        receiver.close()
