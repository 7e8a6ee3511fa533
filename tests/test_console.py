"""The ZMQ console over real loopback sockets: commands, refusals, status stream, CLI, CURVE."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest
import zmq

from follower.cli import main
from follower.config import ConfigError, ConsoleSection, parse_config
from follower.daemon.console import (
    MAX_REQUEST,
    MAX_WIRE,
    STATUS_PERIOD,
    ConsoleClient,
    ConsoleServer,
    ConsoleTimeout,
    CurveClientKeys,
    StatusWatcher,
    create_keys,
    parse_request,
    RequestError,
)

pytestmark = pytest.mark.timeout(30)

# TCP on loopback, opted in: these tests are about the protocol (tests/test_console_access.py: who may talk).
ANY_PORT = ConsoleSection(command="tcp://127.0.0.1:*", status="tcp://127.0.0.1:*", unauthenticated_loopback=True)


class Recorder:
    """A handler that records what it was called with and answers like a small daemon."""

    def __init__(self):
        self.calls: list[dict] = []

    def __call__(self, request: dict) -> dict:
        self.calls.append(request)
        cmd = request["cmd"]
        if cmd == "status":
            return {"state": "passive", "policy": "a1", "ages": {"frame": 0.01}}
        if cmd == "policies":
            return {"policies": ["a1", "a2", "a3"], "active": "a1"}
        if cmd == "use" and request["policy"] not in ("a1", "a2", "a3"):
            return {"ok": False, "error": f"no policy {request['policy']!r}"}
        if cmd == "set" and request["param"] == "boom":
            raise RuntimeError("handler bug")
        if cmd == "set" and request["param"] == "notdict":
            return ["not", "a", "dict"]
        return {"message": f"did {cmd}"}


class Served:
    """A ConsoleServer polled by a background thread (as the tick would poll it)."""

    def __init__(self, config=ANY_PORT, handler=None):
        self.handler = handler or Recorder()
        self.server = ConsoleServer(config, self.handler)
        self._stop = threading.Event()
        self.status: dict | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.server.poll(timeout_ms=20)
            if self.status is not None:
                self.server.publish(self.status)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self.thread.join(5)
        self.server.close()


@pytest.fixture
def served():
    with Served() as s:
        yield s


def ask(endpoint, request, timeout=2.0, curve=None):
    with ConsoleClient(endpoint, timeout=timeout, curve=curve) as c:
        if isinstance(request, bytes):
            return c.request_raw(request)
        return c.request(request)


# -- commands round trip ------------------------------------------------------------------------

ROUND_TRIPS = [
    {"cmd": "status"},
    {"cmd": "policies"},
    {"cmd": "use", "policy": "a2"},
    {"cmd": "engage"},
    {"cmd": "hold"},
    {"cmd": "land"},
    {"cmd": "release"},
    {"cmd": "set", "param": "gain", "value": 0.5},
    {"cmd": "set", "param": "supervisor.holdoff_ms", "value": 200},
    {"cmd": "set", "param": "frames", "value": False},
    {"cmd": "set", "param": "note", "value": "text"},
]


def test_every_command_round_trips_to_the_handler(served):
    ep = served.server.command_endpoint
    assert ep.startswith("tcp://127.0.0.1:") and not ep.endswith("*")
    with ConsoleClient(ep) as client:
        for request in ROUND_TRIPS:
            reply = client.request(request)
            assert reply["ok"] is True, reply
    assert served.handler.calls == ROUND_TRIPS
    # Types survive exactly: 200 stays int, False stays bool.
    assert type(served.handler.calls[8]["value"]) is int and served.handler.calls[9]["value"] is False


def test_handler_reply_is_sent_back(served):
    reply = ask(served.server.command_endpoint, {"cmd": "status"})
    assert reply == {"ok": True, "state": "passive", "policy": "a1", "ages": {"frame": 0.01}}
    reply = ask(served.server.command_endpoint, {"cmd": "use", "policy": "zz"})
    assert reply == {"ok": False, "error": "no policy 'zz'"}


# -- refusals -----------------------------------------------------------------------------------

BAD = [
    (b"not json", "not JSON"),
    (b"", "not JSON"),
    (b"\xff\xfe{", "not JSON"),
    (b"[1, 2]", "JSON object"),
    (b'"status"', "JSON object"),
    (b"null", "JSON object"),
    (b"{}", "missing 'cmd'"),
    (b'{"cmd": 5}', "unknown command"),
    (b'{"cmd": "fly"}', "unknown command"),
    (b'{"cmd": "STATUS"}', "unknown command"),
    (b'{"cmd": "use"}', "missing argument 'policy'"),
    (b'{"cmd": "use", "policy": 2}', "use: policy"),
    (b'{"cmd": "use", "policy": "../../etc/passwd"}', "use: policy"),
    (b'{"cmd": "use", "policy": ""}', "use: policy"),
    (b'{"cmd": "engage", "now": true}', "unexpected argument 'now'"),
    (b'{"cmd": "set", "param": "gain"}', "missing argument 'value'"),
    (b'{"cmd": "set", "param": "gain", "value": null}', "set: value"),
    (b'{"cmd": "set", "param": "gain", "value": [1]}', "set: value"),
    (b'{"cmd": "set", "param": "gain", "value": {"a": 1}}', "set: value"),
    (b'{"cmd": "set", "param": "gain", "value": NaN}', "NaN is not valid JSON"),
    (b'{"cmd": "set", "param": "gain", "value": Infinity}', "Infinity is not valid JSON"),
    (b'{"cmd": "set", "param": "Bad Name", "value": 1}', "set: param"),
    (json.dumps({"cmd": "status", "pad": "x" * MAX_REQUEST}).encode(), "too large"),
]


@pytest.mark.parametrize("raw", [
    b'{"cmd": "status", "cmd": "engage"}',
    b'{"cmd": "use", "policy": "a1", "policy": "a3"}',
    b'{"cmd": "set", "param": "gain", "value": {"a": 1, "a": 2}}',
])
def test_duplicate_keys_are_refused_not_last_one_wins(raw):
    with pytest.raises(RequestError, match="duplicate key '(cmd|policy|a)'"):
        parse_request(raw)


@pytest.mark.parametrize("value, shown", [
    ("null", "null"), ("[1]", "[1]"), ("1e400", "infinity"), ("-1e400", "-infinity"), ('{"a": 1}', '{"a": 1}'),
    ('"' + "x" * 300 + '"', '"xxxx'),
])
def test_a_bad_set_value_names_the_parameter_and_the_types_it_may_have(value, shown):
    with pytest.raises(RequestError) as exc:
        parse_request(('{"cmd": "set", "param": "controller.distance", "value": %s}' % value).encode())
    message = str(exc.value)
    assert message.startswith("set: value for 'controller.distance' must be true or false, a finite number or a "
                              "string of at most 256 characters, got " + shown), message
    assert "\n" not in message and len(message) < 200 and "bool" not in message.replace("true or false", "")


@pytest.mark.parametrize("raw, words", BAD, ids=[f"bad{i}" for i in range(len(BAD))])
def test_parse_request_refuses(raw, words):
    with pytest.raises(RequestError, match=None) as exc:
        parse_request(raw)
    assert words in str(exc.value)


def test_malformed_requests_get_error_replies_and_never_reach_the_handler(served):
    ep = served.server.command_endpoint
    with ConsoleClient(ep) as client:
        for raw, words in BAD:
            reply = client.request_raw(raw)
            assert reply["ok"] is False and words in reply["error"], (raw[:60], reply)
        assert served.handler.calls == []
        assert client.request({"cmd": "status"})["ok"]  # the same socket still works
    assert served.handler.calls == [{"cmd": "status"}]


def test_request_just_under_the_size_limit_is_served(served):
    pad = MAX_REQUEST - len(json.dumps({"cmd": "status", "x": ""}))
    raw = json.dumps({"cmd": "status", "x": "y" * pad}).encode()
    assert len(raw) == MAX_REQUEST
    reply = ask(served.server.command_endpoint, raw)
    assert reply["ok"] is False and "unexpected argument 'x'" in reply["error"]  # judged, not "too large"


def test_multipart_request_gets_an_error_reply(served):
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(served.server.command_endpoint)
    s.send_multipart([b'{"cmd": "status"}', b'{"cmd": "engage"}'])
    assert s.poll(2000)
    reply = json.loads(s.recv())
    s.close()
    assert reply["ok"] is False and "one message frame" in reply["error"]
    assert served.handler.calls == []


def test_message_over_the_wire_limit_is_dropped_and_the_server_lives_on(served):
    ep = served.server.command_endpoint
    with pytest.raises(ConsoleTimeout):
        ask(ep, b"{" + b" " * (MAX_WIRE + 10) + b"}", timeout=0.5)
    assert ask(ep, {"cmd": "status"})["ok"]
    assert served.handler.calls == [{"cmd": "status"}]


def test_handler_errors_still_get_a_reply(served):
    ep = served.server.command_endpoint
    reply = ask(ep, {"cmd": "set", "param": "boom", "value": 1})
    assert reply["ok"] is False and "RuntimeError" in reply["error"]
    reply = ask(ep, {"cmd": "set", "param": "notdict", "value": 1})
    assert reply["ok"] is False and "not a dict" in reply["error"]
    assert ask(ep, {"cmd": "status"})["ok"]


def test_non_finite_numbers_in_replies_become_null():
    import numpy as np

    handler = lambda request: {"x": float("nan"), "v": np.array([1.0, np.inf]), "n": np.float32(2.5)}
    with Served(handler=handler) as s:
        reply = ask(s.server.command_endpoint, {"cmd": "status"})
    assert reply == {"ok": True, "x": None, "v": [1.0, None], "n": 2.5}


def test_poll_never_blocks_without_requests():
    with ConsoleServer(ANY_PORT, Recorder()) as server:
        t0 = time.perf_counter()
        for _ in range(100):
            assert server.poll() == 0
        assert time.perf_counter() - t0 < 0.1


def test_several_clients_are_all_answered(served):
    ep = served.server.command_endpoint
    results = []

    def client(i):
        results.append(ask(ep, {"cmd": "use", "policy": f"a{i % 3 + 1}"})["ok"])

    threads = [threading.Thread(target=client, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5)
    assert results == [True] * 8 and len(served.handler.calls) == 8


# -- status stream ------------------------------------------------------------------------------


def test_status_is_received_by_a_subscriber(served):
    served.status = {"state": "engaged", "faults": [], "t": 1.5}
    with StatusWatcher(served.server.status_endpoint) as w:
        got = None
        for _ in range(50):  # a subscription takes a moment to reach the publisher
            got = w.next(timeout=0.1)
            if got:
                break
    assert got == {"state": "engaged", "faults": [], "t": 1.5}


def test_publish_if_due_gives_10_hz_from_30_hz_ticks():
    with ConsoleServer(ANY_PORT, Recorder()) as server:
        made = []
        sent = [server.publish_if_due(k / 30.0, lambda: made.append(1) or {"k": 1}) for k in range(90)]
    assert sum(sent) == 30 == len(made)  # 3 s at 10 Hz; the status is built only when sent
    assert sent[0] and not sent[1] and not sent[2] and sent[3]
    assert STATUS_PERIOD == pytest.approx(0.1)


# -- the CLI client -----------------------------------------------------------------------------


def test_cli_status_and_commands(served, capsys):
    ep = served.server.command_endpoint
    assert main(["console", "status", "--json", "--endpoint", ep]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["state"] == "passive"
    assert main(["console", "use", "a2", "--endpoint", ep]) == 0
    assert main(["console", "engage", "--endpoint", ep]) == 0
    assert main(["console", "hold", "--endpoint", ep]) == 0
    assert main(["console", "land", "--endpoint", ep]) == 0
    assert main(["console", "policies", "--endpoint", ep]) == 0
    assert main(["console", "set", "gain", "0.25", "--endpoint", ep]) == 0
    assert main(["console", "set", "mode", "fast", "--endpoint", ep]) == 0
    assert served.handler.calls == [
        {"cmd": "status"},
        {"cmd": "use", "policy": "a2"},
        {"cmd": "engage"},
        {"cmd": "hold"},
        {"cmd": "land"},
        {"cmd": "policies"},
        {"cmd": "set", "param": "gain", "value": 0.25},
        {"cmd": "set", "param": "mode", "value": "fast"},
    ]


def test_cli_refused_request_exits_1(served, capsys):
    assert main(["console", "use", "zz", "--endpoint", served.server.command_endpoint]) == 1
    assert "no policy 'zz'" in capsys.readouterr().err


def test_cli_reads_endpoints_from_config(served, tmp_path, capsys):
    cfg = tmp_path / "f.toml"
    cfg.write_text(f'[console]\ncommand = "{served.server.command_endpoint}"\nstatus = "{served.server.status_endpoint}"\n'
                   'unauthenticated_loopback = true\n')
    assert main(["console", "status", "--config", str(cfg)]) == 0
    assert main(["console", "status", "--config", str(tmp_path / "missing.toml")]) == 2  # a bad argument
    assert "no such file" in capsys.readouterr().err


def test_cli_watch(served, capsys):
    served.status = {"state": "hold"}
    assert main(["console", "watch", "--count", "2", "--status-endpoint", served.server.status_endpoint]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [json.loads(l) for l in lines] == [{"state": "hold"}] * 2


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_without_daemon_fails_fast_with_a_clear_error():
    ep = f"tcp://127.0.0.1:{_free_port()}"
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "follower.cli", "console", "status", "--endpoint", ep, "--timeout", "0.5"],
                       capture_output=True, text=True, timeout=20)
    assert p.returncode == 1
    assert "no reply from" in p.stderr and "daemon running" in p.stderr
    assert time.monotonic() - t0 < 15
    p = subprocess.run([sys.executable, "-m", "follower.cli", "console", "watch", "--count", "1", "--timeout", "0.3",
                        "--status-endpoint", ep], capture_output=True, text=True, timeout=20)
    assert p.returncode == 1 and "no status" in p.stderr


# -- CURVE --------------------------------------------------------------------------------------


@pytest.fixture
def curve(tmp_path, capsys):
    keys = tmp_path / "keys"
    assert main(["console", "keys", "--out", str(keys)]) == 0
    out = capsys.readouterr().out
    # The [console] it prints is a config that binds TCP with those keys.
    snippet = out[out.index("[console]"):out.index("\non a client")]
    import tomllib
    printed = parse_config(tomllib.loads(snippet)).console
    assert printed.command.startswith("tcp://") and printed.curve_secret_key == (keys / "server.key_secret").resolve()
    # A second pair that is NOT authorized.
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    zmq.auth.create_certificates(str(stranger), "client")
    config = ConsoleSection(command="tcp://127.0.0.1:*", status="tcp://127.0.0.1:*",
                            curve_secret_key=keys / "server.key_secret", curve_authorized_keys=keys / "authorized")
    with Served(config=config) as s:
        yield s, keys, stranger


def test_keys_layout(curve):
    _, keys, _ = curve
    for name in ("server.key", "server.key_secret", "client.key", "client.key_secret", "authorized/client.key"):
        assert (keys / name).is_file(), name
    assert (keys / "server.key_secret").stat().st_mode & 0o077 == 0


def test_curve_authorized_client_is_answered(curve, capsys):
    s, keys, _ = curve
    ep = s.server.command_endpoint
    assert ask(ep, {"cmd": "status"}, curve=CurveClientKeys.from_dir(keys))["ok"]
    assert main(["console", "engage", "--endpoint", ep, "--keys", str(keys)]) == 0
    assert s.handler.calls == [{"cmd": "status"}, {"cmd": "engage"}]


def test_curve_unauthorized_or_plain_client_gets_no_answer(curve, tmp_path):
    s, keys, stranger = curve
    ep = s.server.command_endpoint
    server_public, _ = zmq.auth.load_certificate(str(keys / "server.key"))
    pub, sec = zmq.auth.load_certificate(str(stranger / "client.key_secret"))
    with pytest.raises(ConsoleTimeout):
        ask(ep, {"cmd": "engage"}, timeout=0.5, curve=CurveClientKeys(server_public, pub, sec))
    with pytest.raises(ConsoleTimeout):
        ask(ep, {"cmd": "engage"}, timeout=0.5)  # no CURVE at all
    assert s.handler.calls == []


def test_curve_status_stream_only_for_authorized(curve):
    s, keys, stranger = curve
    s.status = {"state": "passive"}
    server_public, _ = zmq.auth.load_certificate(str(keys / "server.key"))
    pub, sec = zmq.auth.load_certificate(str(stranger / "client.key_secret"))
    with StatusWatcher(s.server.status_endpoint, curve=CurveClientKeys.from_dir(keys)) as good, \
            StatusWatcher(s.server.status_endpoint, curve=CurveClientKeys(server_public, pub, sec)) as bad, \
            StatusWatcher(s.server.status_endpoint) as plain:
        got = None
        for _ in range(50):
            got = good.next(timeout=0.1)
            if got:
                break
        assert got == {"state": "passive"}
        assert bad.next(timeout=0.3) is None and plain.next(timeout=0.1) is None


def test_remote_bind_without_keys_is_refused_by_config():
    with pytest.raises(ConfigError, match="follower console keys"):
        parse_config({"console": {"command": "tcp://0.0.0.0:5555"}})


def test_create_keys_keeps_an_existing_server_key(tmp_path):
    first = create_keys(tmp_path)
    before = first["server_secret"].read_bytes()
    create_keys(tmp_path, client="laptop")
    assert first["server_secret"].read_bytes() == before
    assert (tmp_path / "authorized" / "laptop.key").is_file()
    with pytest.raises(ValueError):
        create_keys(tmp_path, client="../x")


def test_cli_with_unreadable_keys_exits_1(tmp_path, capsys):
    assert main(["console", "status", "--endpoint", "tcp://127.0.0.1:1", "--keys", str(tmp_path)]) == 1
    assert "cannot load CURVE keys" in capsys.readouterr().err


def test_taken_port_raises_oserror_naming_the_endpoint(served):
    taken = ConsoleSection(command=served.server.command_endpoint, status="tcp://127.0.0.1:*", unauthenticated_loopback=True)
    with pytest.raises(OSError, match="cannot bind the console to tcp://127.0.0.1:"):
        ConsoleServer(taken, Recorder())
    assert ask(served.server.command_endpoint, {"cmd": "status"})["ok"]  # the first server is unharmed
