"""Issue 10, "the loop must never die of something outside it": nothing the console receives, and no
failure inside the console, status publishing or sd_notify, escapes into the tick. Bad inputs are
generated (Hypothesis); the daemon is the real Daemon on the wall clock with the minimal camera, link
and policy of follower.testing (real implementations of follower.core.io, not mocks)."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import threading
import time

import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from follower import testing
from follower.daemon.app import STOP_SIGNALS, Services, run_daemon
from follower.daemon.console import COMMANDS, MAX_DEPTH, MAX_REQUEST, ConsoleServer, RequestError, parse_request
from follower.daemon.notify import Notifier


pytestmark = pytest.mark.timeout(60)

FAST = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.sampled_from(["cmd", "param", "value", "policy",
                                                                               "action", "x"]) | st.text(max_size=5),
                                                             inner, max_size=4),
    max_leaves=30,
)
requestish = st.fixed_dictionaries({"cmd": st.sampled_from(COMMANDS) | st.text(max_size=8)},
                                   optional={"param": json_values, "value": json_values, "policy": json_values,
                                             "action": json_values, "extra": json_values})


def _nested(kinds: list[bool], close: bool) -> bytes:
    opens = b"".join(b"[" if k else b'{"a":' for k in kinds)
    closes = b"".join(b"]" if k else b"}" for k in reversed(kinds)) if close else b""
    return opens + b"1" + closes


def _refused_or_valid(raw: bytes) -> None:
    """parse_request's contract: a normalised request, or RequestError; never anything else."""
    try:
        request = parse_request(raw)
    except RequestError as exc:
        assert str(exc) and "\n" not in str(exc)
    else:
        assert isinstance(request, dict) and request["cmd"] in COMMANDS


# -- the parser ---------------------------------------------------------------------------------


@FAST
@given(st.binary(max_size=MAX_REQUEST + 64))
def test_any_bytes_are_parsed_or_refused(raw):
    _refused_or_valid(raw)


@FAST
@given(json_values | requestish, st.booleans())
def test_any_json_is_parsed_or_refused(value, ascii_only):
    _refused_or_valid(json.dumps(value, ensure_ascii=ascii_only).encode("utf-8", "surrogatepass"))


@FAST
@given(st.lists(st.booleans(), min_size=MAX_DEPTH + 1, max_size=2100), st.booleans())
def test_deep_nesting_is_refused_without_recursing(kinds, close):
    # The example: a 4 KB message of nested brackets made json.loads raise RecursionError.
    raw = _nested(kinds, close)[:MAX_REQUEST]
    with pytest.raises(RequestError, match="nested too deep|too large"):
        parse_request(raw)


def test_the_reported_bracket_bomb_is_refused():
    with pytest.raises(RequestError, match="nested too deep"):
        parse_request(b"[" * MAX_REQUEST)
    with pytest.raises(RequestError, match="nested too deep"):
        parse_request(b'{"cmd": "set", "param": "controller.distance", "value": ' + b"[" * 4000)


@given(st.integers(1, MAX_DEPTH - 1))  # plus the request object itself: at most MAX_DEPTH
def test_nesting_within_the_limit_and_brackets_in_strings_are_fine(depth):
    value = json.dumps(_json_nest(depth))
    request = parse_request(json.dumps({"cmd": "set", "param": "x", "value": "[{" * 100}).encode())
    assert request["value"] == "[{" * 100
    with pytest.raises(RequestError, match="set: value"):  # a list is not a valid value, but it is parsed
        parse_request(('{"cmd": "set", "param": "x", "value": %s}' % value).encode())


def _json_nest(depth: int):
    v: object = 1
    for _ in range(depth):
        v = [v]
    return v


@FAST
@given(st.sampled_from(["NaN", "Infinity", "-Infinity", "1e400", "-1e400", "1" * 4000, '"\\ud800"', "1" * 5000]))
def test_numbers_json_cannot_hold_are_refused_or_kept_finite(token):
    raw = ('{"cmd": "set", "param": "controller.distance", "value": %s}' % token).encode()
    try:
        request = parse_request(raw)
    except RequestError:
        return
    value = request["value"]
    assert isinstance(value, (int, str)) or math.isfinite(value)


# -- a live server: every message gets a JSON answer --------------------------------------------


class LiveDaemon:
    """A real Daemon on the wall clock with the console, status and sd_notify wired by run_daemon, in
    a background thread; requests are sent from the test's thread."""

    def __init__(self, camera_cls=None, link_cls=None, notifier=None, rate_hz=30.0):
        self.daemon, self.config, self.camera, self.link = testing.build_daemon(rate_hz)
        if camera_cls is not None:
            self.daemon.camera = self.camera = camera_cls(self.daemon.clock)
        if link_cls is not None:
            self.daemon.link = self.link = link_cls(self.daemon.clock)
        self.daemon.notifier = notifier  # the tick's watchdog pings, as `follower run` wires it
        self.services = Services(self.daemon, None, notifier)
        self.ticks: list[float] = []
        self.daemon.on_tick = lambda r: self.ticks.append(r.time)
        self.result = self.error = None
        self._ready = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        assert self._ready.wait(10)

    def _run(self):
        async def main():
            self.console = ConsoleServer(self.config.console, self.services.handle)
            self.endpoint = self.console.command_endpoint
            self.loop = asyncio.get_running_loop()
            self._ready.set()
            try:
                return await run_daemon(self.daemon, self.config, console=self.console, services=self.services,
                                        notifier=self.services.notifier, handle_signals=False)
            finally:
                self.console.close()
        try:
            self.result = asyncio.run(main())
        except BaseException as exc:  # noqa: BLE001 - the test asserts there was none
            self.error = exc

    def stop(self):
        self.loop.call_soon_threadsafe(self.daemon.stop)
        self.thread.join(15)
        assert not self.thread.is_alive(), "the daemon did not stop"
        assert self.error is None, f"the daemon died: {self.error!r}"


@pytest.fixture(scope="module")
def live():
    d = LiveDaemon()
    ctx = zmq.Context()
    yield d, ctx
    ctx.term()
    d.stop()


def _ask(ctx, endpoint, frames, timeout=5.0):
    s = ctx.socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(endpoint)
    try:
        s.send_multipart(frames)
        assert s.poll(int(timeout * 1000), zmq.POLLIN), f"no reply to {frames!r:.200}"
        return json.loads(s.recv())
    finally:
        s.close(linger=0)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.binary(max_size=MAX_REQUEST + 16) | (json_values | requestish).map(lambda v: json.dumps(v).encode())
                | st.lists(st.booleans(), min_size=1, max_size=2100).map(lambda k: _nested(k, False)[:MAX_REQUEST]),
                min_size=1, max_size=3))
def test_live_daemon_answers_every_message_and_keeps_ticking(live, frames):
    d, ctx = live
    before = len(d.ticks)
    reply = _ask(ctx, d.endpoint, frames)
    assert isinstance(reply, dict) and isinstance(reply["ok"], bool)
    assert d.thread.is_alive() and d.error is None
    assert _ask(ctx, d.endpoint, [b'{"cmd": "status"}'])["ok"] is True
    deadline = time.monotonic() + 1.0  # both may be served within one tick's poll: wait for the next tick
    while len(d.ticks) <= before and time.monotonic() < deadline:
        time.sleep(0.005)
    assert len(d.ticks) > before  # the tick went on


def test_live_daemon_holds_its_rate_under_the_generated_mix(live):
    d, ctx = live
    import random

    rng = random.Random(7)
    t0, n0 = d.daemon.clock.now(), len(d.ticks)
    socks = []
    for _ in range(32):
        s = ctx.socket(zmq.REQ)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(d.endpoint)
        socks.append(s)
    answered = 0
    deadline = time.monotonic() + 6.0
    for _ in range(3):  # 3 rounds of 32 outstanding requests: 96 generated inputs
        for s in socks:
            s.send_multipart(testing.generate(rng)[1])
        for s in socks:
            assert s.poll(5000, zmq.POLLIN), "a request hung"
            reply = json.loads(s.recv())
            assert isinstance(reply, dict) and isinstance(reply["ok"], bool)
            answered += 1
    for s in socks:
        s.close(linger=0)
    assert time.monotonic() < deadline and answered == 96
    elapsed = d.daemon.clock.now() - t0
    rate = (len(d.ticks) - n0) / elapsed
    assert rate > 0.8 * d.config.daemon.rate_hz, f"tick rate {rate:.1f} Hz during the mix"  # a loaded CI machine: 80 %


# -- failures inside the console, status publishing and sd_notify ------------------------------


class BrokenHealthCamera(testing.StillCamera):
    """A camera whose health() raises: the daemon's status cannot be made."""

    def health(self, now):
        raise RuntimeError("camera health broke")


def test_status_that_raises_is_counted_and_the_tick_goes_on():
    d = LiveDaemon(camera_cls=BrokenHealthCamera)
    ctx = zmq.Context()
    try:
        time.sleep(0.5)  # 10 Hz status publishing fails about 5 times
        reply = _ask(ctx, d.endpoint, [b'{"cmd": "status"}'])
        assert reply["ok"] is False and "RuntimeError" in reply["error"] and "\n" not in reply["error"]
        assert _ask(ctx, d.endpoint, [b'{"cmd": "policies"}'])["ok"] is True
        n = len(d.ticks)
        time.sleep(0.3)
        assert len(d.ticks) > n
    finally:
        ctx.term()
        d.stop()
    assert d.console.errors >= 3  # the status publishes and the status request, all counted
    assert d.result.ticks >= 20


def test_a_notifier_that_cannot_send_is_counted_and_never_raises():
    n = Notifier("/nonexistent/dir/notify", watchdog_interval=0.2)
    assert n.status("x") is False and n.ready() is False and n.watchdog() is False and n.stopping() is False
    assert n.errors == 4
    # A lone surrogate (a vehicle's mode or reason that came off the wire) used to raise UnicodeEncodeError.
    assert n.status("lone surrogate \ud800 in a reason") is False and n.errors == 5


class GarbledLink(testing.HoveringLink):
    """A vehicle that, once `garbled`, stops accepting commands and gives its reason with lone
    surrogates, as an undecodable mode name from the wire would."""

    garbled = False

    def health(self, now):
        if not self.garbled:
            return super().health(now)
        from follower.core.io import Connection, LinkHealth

        return LinkHealth(Connection.CONNECTED, now, accepts_commands=False, reason="mode \udcff\ud800 (pilot)", mode="\udcff")


def test_daemon_with_garbled_status_text_keeps_ticking_and_notifying(tmp_path):
    import socket

    path = tmp_path / "notify"
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(str(path))
    receiver.settimeout(0.2)
    notifier = Notifier(str(path), watchdog_interval=0.2)
    d = LiveDaemon(link_cls=GarbledLink, notifier=notifier)
    ctx = zmq.Context()
    messages = []
    try:
        time.sleep(0.3)
        assert _ask(ctx, d.endpoint, [b'{"cmd": "engage"}'])["ok"] is True
        time.sleep(0.8)  # engaged after the hold-off
        d.link.garbled = True  # -> PASSIVE with the vehicle's reason: a STATUS= notification with surrogates
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            try:
                messages.append(receiver.recv(4096))
            except TimeoutError:
                pass
        n = len(d.ticks)
        time.sleep(0.3)
        assert len(d.ticks) > n + 3
    finally:
        ctx.term()
        d.stop()
        receiver.close()
    assert d.error is None and d.result.ticks >= 60
    assert any(b"WATCHDOG=1" in m for m in messages)
    garbled = [m for m in messages if m.startswith(b"STATUS=") and b"??" in m]
    assert garbled, messages  # sent, with the surrogates replaced
    assert d.services.errors == {}  # handled inside Notifier: nothing reached the services' backstop


# -- signals ---------------------------------------------------------------------------------


@pytest.mark.parametrize("sig", STOP_SIGNALS, ids=lambda s: signal.Signals(s).name)
def test_every_stop_signal_hovers_and_returns(sig):
    assert {signal.SIGHUP, signal.SIGQUIT, signal.SIGTERM} <= set(STOP_SIGNALS)
    daemon, config, camera, link = testing.build_daemon(30.0)
    console_config = config.console

    async def main():
        console = ConsoleServer(console_config, lambda r: {"ok": True})
        loop = asyncio.get_running_loop()
        loop.call_later(0.3, lambda: daemon.request("engage"))
        loop.call_later(0.8, os.kill, os.getpid(), sig)
        try:
            return await asyncio.wait_for(run_daemon(daemon, config, console=console), 10)
        finally:
            console.close()

    hovers_before = link.hovers
    stats = asyncio.run(main())
    assert 15 <= stats.ticks <= 60  # ended by the signal, not by a timeout
    assert link.sent > 0 and link.hovers > hovers_before  # was flying; hovered on the way out
    # The handlers are removed again: the default action is back (SIGQUIT would dump core).
    assert signal.getsignal(sig) in (signal.SIG_DFL, signal.default_int_handler)


def test_the_startup_heap_is_frozen_out_of_the_collector_before_the_flight():
    import gc

    daemon, config, camera, link = testing.build_daemon(30.0)
    frozen = []
    daemon.on_tick = lambda r: frozen.append(gc.get_freeze_count())

    async def main():
        console = ConsoleServer(config.console, lambda r: {"ok": True})
        try:
            return await run_daemon(daemon, config, console=console, duration=0.2, handle_signals=False)
        finally:
            console.close()

    gc.unfreeze()
    try:
        asyncio.run(main())
        # the policies, sessions and modules loaded before the first tick are frozen: a full collection
        # in flight walks only what the flight allocated
        assert frozen and frozen[0] > 10_000
        assert len(gc.get_objects()) < frozen[0]
    finally:
        gc.unfreeze()
