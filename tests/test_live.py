"""The live view: a real Foxglove WebSocket client watches the daemon fly the simulated world.

The client speaks the Foxglove WebSocket protocol itself (the `websockets` library; subprotocol
"foxglove.sdk.v1", which foxglove-sdk servers speak: the same protocol as "foxglove.websocket.v1"
under its new name): it reads the advertised channels, subscribes to all of them and decodes the
binary message frames. The channels must be the flight log's, schema for schema.
"""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from follower.cli import main
from follower.config import ConfigError, LiveSection, parse_config
from follower.daemon.flightlog import FlightLog, read_flight
from follower.daemon.live import LiveView
from follower.daemon.runtime import Daemon
from follower.daemon.topics import ANNOTATIONS, FRAME, TICK, TRANSITION, decode, topics
from follower.sim.render import Renderer
from tests.simflight import TruePosePolicy, make_flight
from tests.sockets import free_port

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


class FoxgloveClient:
    """Just enough of a Foxglove WebSocket client: channels, subscribe, message data (opcode 1)."""

    def __init__(self, url: str):
        self.ws = connect(url, subprotocols=SUBPROTOCOLS, open_timeout=5, close_timeout=1, max_size=2**24).__enter__()
        self.server_info: dict = {}
        self.channels: dict[int, dict] = {}
        while not (self.server_info and len(self.channels) == len(topics())):
            op = json.loads(self.ws.recv(timeout=5))
            if op["op"] == "serverInfo":
                self.server_info = op
            elif op["op"] == "advertise":
                self.channels.update({c["id"]: c for c in op["channels"]})
        self.messages: list[tuple[str, int, bytes]] = []  # topic, log time, payload
        self._subscriptions: dict[int, str] = {}
        self._thread = threading.Thread(target=self._read, daemon=True)

    def subscribe_all(self) -> None:
        self._subscriptions = {i: c["topic"] for i, c in enumerate(self.channels.values())}
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": c["id"]} for i, c in enumerate(self.channels.values())]}))
        self._thread.start()

    def _read(self) -> None:
        try:
            while True:
                frame = self.ws.recv()
                if isinstance(frame, bytes) and frame[0] == 1:
                    _, subscription, log_time = struct.unpack_from("<BIQ", frame)
                    self.messages.append((self._subscriptions[subscription], log_time, frame[13:]))
        except (ConnectionClosed, OSError):
            pass

    def close(self) -> None:
        self.ws.close()
        self._thread.join(5)


@pytest.fixture(scope="module")
def renderer():
    r = Renderer()
    yield r
    r.close()


def test_live_view_streams_the_flight_logs_channels_as_the_daemon_flies(renderer, tmp_path):
    live = LiveView(LiveSection(enabled=True, port=free_port()))
    assert live.url.startswith("ws://127.0.0.1:")  # loopback unless configured otherwise
    log_path = tmp_path / "f.mcap"
    flight, clock, camera, link = make_flight(renderer, 0)
    config = parse_config({"daemon": {"inference_deadline_ms": 1000}, "policies": {"load": ["truth"], "active": "truth"}})
    records, status = [], {}
    daemon = Daemon(config, camera, link, {"truth": TruePosePolicy(flight)}, clock, flight_log=FlightLog(log_path),
                    live=live, on_tick=records.append)
    client = FoxgloveClient(live.url)
    client.subscribe_all()
    time.sleep(0.5)  # the protocol does not acknowledge a subscription: give it time to reach the server

    def fly():
        return daemon.fly(3.0, [(0.5, "engage"), (2.9, lambda: status.update(daemon.status()))])

    try:
        asyncio.run(fly())
    finally:
        client.close()

    # Channels: the flight log's, topic for topic and schema for schema.
    with open(log_path, "rb") as f:
        summary = make_reader(f).get_summary()
    logged = {c.topic: (c.message_encoding, summary.schemas[c.schema_id]) for c in summary.channels.values()}
    live_channels = {c["topic"]: c for c in client.channels.values()}
    assert set(live_channels) == set(logged) == {TICK, TRANSITION, FRAME, ANNOTATIONS}
    for topic, c in live_channels.items():
        encoding, schema = logged[topic]
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == (encoding, schema.name, schema.encoding)
        assert json.loads(c["schema"]) == json.loads(schema.data)

    # Messages arrived, decode, and are the flight log's messages.
    got = {topic: [(t, payload) for tp, t, payload in client.messages if tp == topic] for topic in live_channels}
    assert len(got[TICK]) >= 30 and len(got[FRAME]) >= 30 and len(got[ANNOTATIONS]) >= 30, {k: len(v) for k, v in got.items()}
    log_ticks = {t: v for topic, t, v in read_flight(log_path, decode_frames=False) if topic == TICK}
    for t, payload in got[TICK]:
        assert decode(TICK, payload) == log_ticks[t]
    states = {decode(TICK, p)["state"] for _, p in got[TICK]}
    assert "engaged" in states
    image = decode(FRAME, got[FRAME][-1][1])
    assert image.shape == (60, 108, 3) and image.dtype == np.uint8 and image.mean() > 20
    engaged = [decode(ANNOTATIONS, p) for _, p in got[ANNOTATIONS]]
    drawn = [a for a in engaged if a["circles"] and a["points"]]  # the estimated head and the command
    assert drawn and all(0 <= a["circles"][0]["position"]["x"] <= 108 for a in drawn)
    assert any(decode(TRANSITION, p)["target"] == "engaged" for _, p in got[TRANSITION])
    assert status["live"]["state"] == "writing" and status["live"]["written"] > 0


def test_live_section_is_off_by_default_and_strict():
    live = parse_config({}).live
    assert (live.enabled, live.host, live.port) == (False, "127.0.0.1", 8765)
    for bad in ({"port": 0}, {"port": 65536}, {"port": 8765.0}, {"enabled": "yes"}, {"enabled": 1},
                {"host": ""}, {"host": "a b"}, {"colour": "red"}):
        with pytest.raises(ConfigError) as exc:
            parse_config({"live": bad})
        assert "live." in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.42.10", "ground-station.local"])
def test_the_live_view_beyond_loopback_needs_the_explicit_opt_in(tmp_path, capsys, host):
    from follower.cli import main

    config = tmp_path / "live.toml"
    config.write_text(f'[live]\nhost = "{host}"\n')
    assert main(["config", "check", str(config)]) == 2
    err = capsys.readouterr().err
    assert f"live.host = {host!r}" in err and "live.beyond_loopback = true" in err and err.count("\n") == 1, err
    assert parse_config({"live": {"host": host, "beyond_loopback": True}}).live.host == host
    for loopback in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        assert parse_config({"live": {"host": loopback}}).live.host == loopback


def test_a_live_port_taken_is_one_line_and_exit_2_and_leaves_no_flight_log(tmp_path, capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(OSError) as exc:
            LiveView(LiveSection(port=port))
        assert f"127.0.0.1:{port}" in str(exc.value)
        cfg = tmp_path / "daemon.toml"
        cfg.write_text(
            f'[policies]\ndir = "{ROOT / "policies"}"\nload = ["a1"]\nactive = "a1"\n'
            f'[console]\ncommand = "tcp://127.0.0.1:{free_port()}"\nstatus = "tcp://127.0.0.1:{free_port()}"\n'
            'unauthenticated_loopback = true\n'
            f'[log]\ndir = "{tmp_path / "flights"}"\n[live]\nport = {port}\n'
        )
        assert main(["run", "--config", str(cfg), "--live", "--duration", "1"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "live view" in errors[0]
    assert list((tmp_path / "flights").glob("*.mcap")) == []


def test_a_viewer_that_never_reads_and_a_server_stopped_mid_flight_change_nothing_the_vehicle_gets(renderer):
    config = parse_config({"daemon": {"inference_deadline_ms": 1000}, "policies": {"load": ["truth"], "active": "truth"}})

    def fly(live=None, actions=()):
        flight, clock, camera, link = make_flight(renderer, 0)
        records = []
        daemon = Daemon(config, camera, link, {"truth": TruePosePolicy(flight)}, clock, live=live, on_tick=records.append)

        asyncio.run(daemon.fly(3.0, [(0.5, "engage"), *actions]))
        return daemon, [(r.tick, r.state, r.command) for r in records]

    _, baseline = fly()
    live = LiveView(LiveSection(port=free_port()))
    stalled = FoxgloveClient(live.url)  # subscribes, then never reads: its backlog fills
    stalled._thread = threading.Thread(target=lambda: None)
    stalled.subscribe_all()
    time.sleep(0.5)
    try:
        daemon, flown = fly(live, actions=[(1.5, live.close)])  # the server goes away mid-flight
    finally:
        stalled.ws.close()
    assert flown == baseline and daemon.stats.deadline_misses == 0
    assert daemon.outlets["live view"].status()["written"] > 0


def test_the_demo_video_and_the_annotations_draw_the_same_overlay():
    from follower.daemon.overlay import annotations, draw

    record = {"policy": "a1", "state": "engaged", "pose": [1.5, 0.0, 0.0, 0.0], "command": [0.5, 0.0, 0.1, 0.0]}
    a = annotations(record, {"sec": 1, "nsec": 0})
    (circle,) = a["circles"]
    (arrow,) = a["points"]
    assert (circle["position"]["x"], circle["position"]["y"]) == (54.0, 30.0)  # straight ahead: the centre
    assert [(p["x"], p["y"]) for p in arrow["points"]] == [(54.0, 50.0), (54.0, 45.0)]  # forward: up
    assert [t["text"] for t in a["texts"]] == ["A1  engaged", "vz +0.10  wz +0.00"]
    image = draw(np.full((60, 108, 3), 40, np.uint8), record)  # BGR, 4x
    u, v, r = (int(4 * circle["position"]["x"]), int(4 * circle["position"]["y"]), int(2 * circle["diameter"]))
    b, g, red = image[v, u + r].astype(int)  # the cyan head circle (anti-aliased), where the annotation puts it
    assert b > 150 and g > 150 and red < 60
    assert tuple(image[4 * 47, 4 * 54]) == (0, 255, 255)  # the yellow arrow, between its two points
    nothing = annotations({"policy": "a2", "state": "hold", "pose": None, "command": None}, {"sec": 1, "nsec": 0})
    assert nothing["circles"] == [] and nothing["points"] == [] and len(nothing["texts"]) == 1
