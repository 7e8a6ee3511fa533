"""BebopLink over real loopback sockets: against the simulated Bebop in its own process (handshake,
settings, take-off, signs proven by flight, hover when commands stop, the dead-man with a blocked
event loop, a flood of garbage, losing and finding the drone again), and against small drones written
here on the codec for what the simulator cannot show (missing settings, handshake failures)."""

import asyncio
import json
import math
import socket
import struct
import time

import numpy as np
import pytest

from follower.config import BebopLink as BebopConfig
from follower.config import ConfigError, parse_config
from follower.core.io import Battery, Connection, Link
from follower.core.types import Control
from follower.links.bebop.codec import ArNetwork, CommandReceived, Frame, FrameType
from follower.links.bebop.discovery import HandshakeError, HandshakeRequest, HandshakeResponse, handshake, parse_request
from follower.links.bebop.actions import FlightAction
from follower.links.bebop.link import BebopLink, parse_pose, pcmd_percent, sdp_text
from tests.test_sim_bebop import SimProcess, free_port, heading_frame

G = 9.81
RATE = 30.0  # Hz, the daemon's tick


class Clock:
    now = staticmethod(time.monotonic)


def config(port: int, **extra) -> BebopConfig:
    return BebopConfig(kind="bebop", host="127.0.0.1", discovery_port=port, d2c_port=free_port(socket.SOCK_DGRAM),
                       **extra)


async def wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        await asyncio.sleep(0.02)
    raise AssertionError(f"{what} not reached within {timeout:g} s")


async def fly(link, command, seconds: float) -> None:
    """send() at the daemon's rate for `seconds`."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        link.send(np.asarray(command, dtype=float), Clock.now())
        await asyncio.sleep(1.0 / RATE)


async def with_link(cfg, scenario, timeout: float = 30.0):
    """Run `scenario(link)` while the link's run() task runs; close() must end run()."""
    link = BebopLink(cfg, Clock())
    task = asyncio.ensure_future(link.run())
    try:
        async with asyncio.timeout(timeout):
            return await scenario(link)
    finally:
        link.close()
        await asyncio.wait_for(task, 3.0)


def run_with_link(cfg, scenario, timeout: float = 30.0):
    return asyncio.run(with_link(cfg, scenario, timeout))


async def connected_and_landed(link, sim) -> None:
    await wait_for(lambda: link.health(Clock.now()).connection == Connection.CONNECTED, 5.0, "connected")
    await wait_for(lambda: link.flying_state == "landed" and link.latest() is not None, 5.0, "landed with odometry")


async def take_off(link) -> None:
    ok, message = link.vehicle("takeoff", Clock.now())
    assert ok, message
    await wait_for(lambda: link.health(Clock.now()).accepts_commands, 6.0, "hovering and accepting commands")


@pytest.fixture(scope="module")
def sim():
    process = SimProcess()
    yield process
    assert process.stop() == 0


@pytest.fixture
def landed_sim(sim):
    yield sim
    sim.client.pilot("land")
    deadline = time.monotonic() + 10.0
    while sim.bebop()["flying_state"] not in ("landed", "emergency") and time.monotonic() < deadline:
        time.sleep(0.05)


# -- units and signs (pure) ------------------------------------------------------------------------


def test_pcmd_percent_follows_the_xml_signs_and_the_drones_limits():
    tilt, rotation, vertical = math.radians(15.0), math.radians(100.0), 1.0
    full = G * math.tan(tilt)
    assert pcmd_percent(Control(full, 0, 0, 0), tilt, rotation, vertical) == (0, 100, 0, 0)  # forward: pitch > 0
    assert pcmd_percent(Control(0, full / 2, 0, 0), tilt, rotation, vertical)[0] < -45  # left: roll < 0 (right > 0)
    assert pcmd_percent(Control(0, 0, 0, rotation / 2), tilt, rotation, vertical) == (0, 0, -50, 0)  # ccw: yaw < 0
    assert pcmd_percent(Control(0, 0, -0.25, 0), tilt, rotation, vertical) == (0, 0, 0, -25)  # down: gaz < 0
    assert pcmd_percent(Control(100, -100, 9, -9), tilt, rotation, vertical) == (100, 100, 100, 100)  # clipped
    # The exact atan form: half the tilt, not half the acceleration.
    assert pcmd_percent(Control(G * math.tan(tilt / 2), 0, 0, 0), tilt, rotation, vertical)[1] == 50
    # The authors' linear map (a / 2.83, wz / 1.75) agrees for small commands at their limits.
    assert abs(pcmd_percent(Control(0.5, 0, 0, 0), math.atan(2.83 / G), 1.75, 1.0)[1] - 100 * 0.5 / 2.83) <= 1


def test_sdp_describes_the_h264_rtp_stream():
    text = sdp_text("192.168.42.1", 55004)
    assert "m=video 55004 RTP/AVP 96" in text and "a=rtpmap:96 H264/90000" in text and "c=IN IP4 192.168.42.1" in text


def test_config_fields_have_ranges():
    cfg = parse_config({"link": {"kind": "bebop", "pose_feed": "127.0.0.1:5700", "sdp_path": "run/bebop.sdp"}}).link
    assert (cfg.deadman_ms, cfg.link_timeout_ms, cfg.stream_port, cfg.pose_feed) == (150, 1000, 55004, "127.0.0.1:5700")
    for bad in ({"link_timeout_ms": 0}, {"pose_feed": "nowhere"}, {"odometry_lag_ms": -1}, {"stream_port": 70000},
                {"handshake_timeout_ms": 1e9}, {"deadman_ms": 5000}):
        with pytest.raises(ConfigError, match=f"link.{next(iter(bad))}"):
            parse_config({"link": {"kind": "bebop", **bad}})


def test_the_link_is_a_core_link():
    assert isinstance(BebopLink(config(1), Clock()), Link)


def test_vehicle_actions_that_need_no_drone():
    link = BebopLink(config(1), Clock())
    for action in ("arm", "disarm"):
        ok, message = link.vehicle(action, 0.0)
        assert not ok and "take-off" in message
    assert link.vehicle("guided", 0.0)[0] is True
    ok, message = link.vehicle("takeoff", 0.0)
    assert not ok and message.startswith("not connected")
    assert link.vehicle("loop", 0.0)[0] is False
    health = link.health(0.0)
    assert health.connection == Connection.CONNECTING and not health.accepts_commands


# -- against the simulated Bebop --------------------------------------------------------------------


def test_handshake_settings_takeoff_and_signs_proven_by_flight(landed_sim, tmp_path):
    sim = landed_sim
    sdp = tmp_path / "bebop.sdp"

    async def scenario(link):
        assert link.health(Clock.now()).connection == Connection.CONNECTING
        await connected_and_landed(link, sim)
        health = link.health(Clock.now())
        assert health.mode == "landed" and health.airborne is False and not health.accepts_commands
        assert "landed" in health.reason
        assert health.detail["max_tilt_deg"] == pytest.approx(15.0)
        assert health.detail["max_rotation_speed_dps"] == pytest.approx(100.0)
        assert health.detail["max_vertical_speed"] == pytest.approx(1.0)
        assert sdp.read_text() == sdp_text("127.0.0.1", 55004)
        await wait_for(lambda: sim.bebop()["video_enabled"] and link.health(Clock.now()).detail["video"] == "enabled",
                       2.0, "video enabled")
        await take_off(link)
        assert link.health(Clock.now()).mode == "hovering" and link.health(Clock.now()).airborne

        async def flown(command, seconds=1.2):
            before = sim.truth()
            odometry_before = link.latest().odometry
            await fly(link, command, seconds)
            after = sim.truth()
            forward, left = heading_frame(before)
            d = np.subtract(after["position"], before["position"])
            reckoned = np.subtract(link.latest().odometry.position, odometry_before.position)
            return (d[:2] @ forward, d[:2] @ left, d[2], math.remainder(after["yaw"] - before["yaw"], 2 * math.pi),
                    d, reckoned)

        fwd, lft, up, turn, d, reckoned = await flown((1.0, 0, 0, 0))
        assert fwd > 0.3 and abs(lft) < 0.2 and abs(up) < 0.15  # forward along its heading
        odometry = link.latest().odometry
        assert odometry.vx > 0.3 and abs(odometry.vy) < 0.3  # and the link's odometry says so
        assert math.remainder(odometry.yaw - sim.truth()["yaw"], 2 * math.pi) == pytest.approx(0.0, abs=0.05)
        assert np.hypot(*(reckoned[:2] - d[:2])) < 0.35  # dead reckoning follows the truth
        await fly(link, (0, 0, 0, 0), 0.8)
        fwd, lft, up, turn, *_ = await flown((0, 1.0, 0, 0))
        assert lft > 0.3  # +ay: to its left
        fwd, lft, up, turn, *_ = await flown((0, 0, 0, 0.8))
        assert turn > 0.4  # +wz: counter-clockwise seen from above
        fwd, lft, up, turn, *_ = await flown((0, 0, 0.6, 0))
        assert up > 0.3  # +vz: climbs
        last = sim.bebop()["last_pcmd"]
        assert last["flag"] == 1 and last["gaz"] == 60 and last["timestampAndSeqNum"] >> 24 == (link._pcmd_seq - 1) % 256
        # Commands stop: the link's own dead-man sends hover PCMDs and the drone stops.
        count = sim.bebop()["pcmd_flag0_count"]
        await asyncio.sleep(1.0)
        bebop = sim.bebop()
        assert bebop["last_pcmd"]["flag"] == 0 and bebop["pcmd_flag0_count"] - count >= 8  # 50 ms apart
        assert bebop["flying_state"] == "hovering" and np.hypot(*sim.truth()["velocity"][:2]) < 0.3
        link.land(Clock.now())
        await wait_for(lambda: link.flying_state == "landed", 8.0, "landed")
        assert sim.truth()["position"][2] == pytest.approx(0.0, abs=0.02)
        await wait_for(lambda: link.latest().landed, 1.0, "a landed odometry sample")

    run_with_link(config(sim.discovery_port, sdp_path=str(sdp)), scenario)


def test_deadman_keeps_working_while_the_event_loop_is_blocked(landed_sim):
    sim = landed_sim

    async def scenario(link):
        await connected_and_landed(link, sim)
        await take_off(link)
        ok, message = link.vehicle("takeoff", Clock.now())
        assert not ok and "only when landed" in message
        await fly(link, (1.5, 0, 0, 0), 0.8)
        before = sim.bebop()
        t_block = sim.truth()["t"]
        time.sleep(1.0)  # the loop is blocked: no send(), no receive; the thread goes on
        bebop = sim.bebop()
        assert bebop["pcmd_flag0_count"] - before["pcmd_flag0_count"] >= 8  # about 17 at 50 ms
        assert bebop["last_pcmd"]["flag"] == 0 and bebop["last_pcmd_time"] > t_block + 0.5
        assert np.hypot(*sim.truth()["velocity"][:2]) < 0.5  # braking, not flying on
        await asyncio.sleep(0.3)
        assert link.health(Clock.now()).connection == Connection.CONNECTED  # the backlog is read
        ok, message = link.vehicle("emergency", Clock.now())
        assert ok
        await wait_for(lambda: link.flying_state == "emergency", 2.0, "emergency reported")
        assert not sim.truth()["motors"] and not link.health(Clock.now()).accepts_commands

    run_with_link(config(sim.discovery_port), scenario)


def test_a_flood_of_garbage_from_another_port_is_dropped_counted_and_survived(landed_sim):
    sim = landed_sim
    cfg = config(sim.discovery_port)

    async def scenario(link):
        await connected_and_landed(link, sim)
        rng = np.random.default_rng(5)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
            attacker.bind(("127.0.0.1", 0))
            for burst in range(100):  # 10k datagrams, in bursts the kernel buffer can hold
                for _ in range(100):
                    attacker.sendto(rng.bytes(int(rng.integers(0, 40))), ("127.0.0.1", cfg.d2c_port))
                await asyncio.sleep(0.003)
        flood_end = Clock.now()
        await asyncio.sleep(0.6)
        health = link.health(Clock.now())
        assert health.connection == Connection.CONNECTED
        assert link.latest().received > flood_end  # odometry still flows
        # Not from the drone's port: counted and never decoded (the codec's own fuzzing is in test_bebop_codec).
        assert health.detail["foreign_datagrams"] >= 5000
        assert sum(health.detail["codec"].get(k, 0) for k in ("malformed_frames", "malformed_commands")) == 0

    run_with_link(cfg, scenario)


def test_external_pose_feed_replaces_dead_reckoning(landed_sim):
    sim = landed_sim
    pose_port = free_port(socket.SOCK_DGRAM)
    cfg = config(sim.discovery_port, pose_feed=f"127.0.0.1:{pose_port}", pose_max_age_ms=300)

    async def scenario(link):
        await connected_and_landed(link, sim)
        assert link.health(Clock.now()).detail["position_source"] == "dead reckoning"
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as feed:
            feed.sendto(b"{not json", ("127.0.0.1", pose_port))
            feed.sendto(json.dumps({"position": [1, 2], "yaw": 0}).encode(), ("127.0.0.1", pose_port))
            for _ in range(10):
                feed.sendto(json.dumps({"position": [2.0, -1.0, 0.0], "yaw": 1.0}).encode(), ("127.0.0.1", pose_port))
                await asyncio.sleep(0.05)
            await wait_for(lambda: link.latest().odometry.position == (2.0, -1.0, 0.0), 1.0, "external position")
        odometry = link.latest().odometry
        assert odometry.yaw == pytest.approx(1.0, abs=0.02)
        health = link.health(Clock.now())
        assert health.detail["position_source"] == "external" and health.detail["pose_feed_malformed"] == 2
        await asyncio.sleep(0.6)  # the feed stops: dead reckoning goes on from the last pose, in its frame
        assert link.health(Clock.now()).detail["position_source"] == "dead reckoning"
        assert link.latest().odometry.position[:2] == pytest.approx((2.0, -1.0), abs=0.01)
        assert link.latest().odometry.yaw == pytest.approx(1.0, abs=0.05)

    run_with_link(cfg, scenario)


def test_lost_then_found_again_after_the_drone_restarts():
    first = SimProcess()
    port = first.discovery_port
    cfg = config(port, link_timeout_ms=300)

    async def scenario(link):
        await connected_and_landed(link, first)
        assert first.stop() == 0
        await wait_for(lambda: link.health(Clock.now()).connection == Connection.LOST, 2.0, "lost")
        health = link.health(Clock.now())
        assert "no data from the Bebop" in health.reason and not health.accepts_commands
        second = SimProcess(discovery_port=port)
        try:
            await wait_for(lambda: link.health(Clock.now()).connection == Connection.CONNECTED, 8.0, "found again")
            assert link.health(Clock.now()).detail["handshakes"] == 2 and second.bebop()["handshakes"] == 1
        finally:
            assert second.stop() == 0

    run_with_link(cfg, scenario)


# -- against small drones written here ---------------------------------------------------------------


class PartialDrone:
    """A drone that answers the handshake and then sends only what a test tells it to."""

    def __init__(self):
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp.setblocking(False)
        self.net = ArNetwork("device")
        self.controller = None
        self.received = []

    async def serve_handshake(self, reader, writer):
        request = parse_request(await reader.read(4096))
        self.controller = ("127.0.0.1", request.d2c_port)
        writer.write(HandshakeResponse(status=0, c2d_port=self.udp.getsockname()[1]).encode())
        await writer.drain()
        writer.close()

    def send(self, name, **args):
        self.net.send(name, time.monotonic(), **args)
        for datagram in self.net.datagrams_to_send():
            self.udp.sendto(datagram, self.controller)

    async def pump(self, seconds: float):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data = self.udp.recv(65535)
            except BlockingIOError:
                await asyncio.sleep(0.01)
                continue
            self.received += [e.command for e in self.net.feed(data, time.monotonic()) if isinstance(e, CommandReceived)]
            for datagram in self.net.datagrams_to_send():
                self.udp.sendto(datagram, self.controller)


def test_refuses_to_engage_until_all_three_limits_are_known():
    drone = PartialDrone()

    async def main():
        server = await asyncio.start_server(drone.serve_handshake, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]

        async def scenario(link):
            await wait_for(lambda: drone.controller is not None, 3.0, "handshake")
            await drone.pump(0.2)
            asked = [c.name for c in drone.received]
            assert asked[:3] == ["common.Settings.AllSettings", "common.Common.AllStates",
                                 "ardrone3.MediaStreaming.VideoEnable"]
            drone.send("ardrone3.PilotingState.FlyingStateChanged", state=2)
            drone.send("ardrone3.PilotingSettingsState.MaxTiltChanged", current=20.0, min=5.0, max=30.0)
            drone.send("ardrone3.SpeedSettingsState.MaxVerticalSpeedChanged", current=2.0, min=0.5, max=2.5)
            drone.send("ardrone3.SpeedSettingsState.MaxRotationSpeedChanged", current=math.nan, min=10.0, max=200.0)
            await drone.pump(0.3)
            health = link.health(Clock.now())
            assert health.connection == Connection.CONNECTED and health.mode == "hovering"
            assert not health.accepts_commands and "max rotation speed" in health.reason
            assert "max tilt" not in health.reason and health.detail["bad_values"] == 1
            pcmds = lambda: [c.args for c in drone.received if c.name == "ardrone3.Piloting.PCMD"]
            assert pcmds() == []  # passive until the first send(): no dead-man yet
            link.send(np.array([1.0, 0, 0, 0]), Clock.now())  # cannot be scaled: sent as a hover
            await drone.pump(0.08)  # within the dead-man's 150 ms: only what send() sent
            (pcmd,) = pcmds()
            assert pcmd["flag"] == 0 and pcmd["pitch"] == 0
            assert link.health(Clock.now()).detail["unscaled_commands"] == 1
            drone.send("ardrone3.SpeedSettingsState.MaxRotationSpeedChanged", current=50.0, min=10.0, max=200.0)
            await drone.pump(0.3)
            assert link.health(Clock.now()).accepts_commands
            link.send(np.array([G * math.tan(math.radians(10.0)), 0, -1.0, math.radians(25.0)]), Clock.now())
            await drone.pump(0.2)
            (pcmd,) = [p for p in pcmds() if p["flag"] == 1]
            assert (pcmd["roll"], pcmd["pitch"], pcmd["yaw"], pcmd["gaz"]) == (0, 50, -50, -50)
            assert pcmds()[-1]["flag"] == 0  # and the dead-man's hovers after it
            assert link.health(Clock.now()).detail["codec"]["acknowledged"] >= 3  # the drone acked our commands

        try:
            await with_link(config(port), scenario, 10.0)
        finally:
            server.close()
            drone.udp.close()

    asyncio.run(main())


def test_handshake_failures_are_clear_and_retried_with_backoff():
    async def main():
        closed_port = free_port()
        with pytest.raises(HandshakeError, match=f"127.0.0.1:{closed_port}: cannot connect"):
            await handshake("127.0.0.1", closed_port, HandshakeRequest(d2c_port=1), 1.0)

        attempts = []

        async def silent(reader, writer):
            attempts.append(time.monotonic())
            await reader.read(4096)  # reads the request, never answers

        async def refusing(reader, writer):
            await reader.read(4096)
            writer.write(HandshakeResponse(status=-1, c2d_port=0).encode())
            await writer.drain()
            writer.close()

        async def garbage(reader, writer):
            writer.write(b"\xff\xfe not json\0")
            await writer.drain()
            writer.close()

        servers = [await asyncio.start_server(h, "127.0.0.1", 0) for h in (silent, refusing, garbage)]
        silent_port, refusing_port, garbage_port = (s.sockets[0].getsockname()[1] for s in servers)
        try:
            with pytest.raises(HandshakeError, match="no handshake answer within 0.2 s"):
                await handshake("127.0.0.1", silent_port, HandshakeRequest(d2c_port=1), 0.2)
            with pytest.raises(HandshakeError, match="refused the connection"):
                await handshake("127.0.0.1", refusing_port, HandshakeRequest(d2c_port=1), 1.0)
            with pytest.raises(HandshakeError, match="not JSON"):
                await handshake("127.0.0.1", garbage_port, HandshakeRequest(d2c_port=1), 1.0)
            attempts.clear()
            link = BebopLink(config(silent_port, handshake_timeout_ms=200), Clock())
            task = asyncio.ensure_future(link.run())
            await asyncio.sleep(2.0)
            health = link.health(Clock.now())
            link.close()
            await asyncio.wait_for(task, 3.0)
            assert health.connection == Connection.CONNECTING
            assert "no handshake answer within 0.2 s (retrying in" in health.reason
            # Backoff 0.5 s, 1 s, ... after each 0.2 s timeout: 3 tries in 2 s, not one per 0.2 s.
            assert 2 <= len(attempts) <= 4
            assert attempts[-1] - attempts[-2] > 0.9
        finally:
            for server in servers:
                server.close()

    asyncio.run(main())


def with_partial_drone(scenario, timeout: float = 10.0, **extra):
    """Run `scenario(link, drone)` with the link connected to a PartialDrone."""
    drone = PartialDrone()

    async def main():
        server = await asyncio.start_server(drone.serve_handshake, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]

        async def connected(link):
            await wait_for(lambda: drone.controller is not None, 3.0, "handshake")
            await drone.pump(0.1)
            return await scenario(link, drone)

        try:
            await with_link(config(port, **extra), connected, timeout)
        finally:
            server.close()
            drone.udp.close()

    asyncio.run(main())


def report_limits(drone, state: int) -> None:
    drone.send("ardrone3.PilotingState.FlyingStateChanged", state=state)
    drone.send("ardrone3.PilotingSettingsState.MaxTiltChanged", current=15.0, min=5.0, max=30.0)
    drone.send("ardrone3.SpeedSettingsState.MaxVerticalSpeedChanged", current=1.0, min=0.5, max=2.5)
    drone.send("ardrone3.SpeedSettingsState.MaxRotationSpeedChanged", current=100.0, min=10.0, max=200.0)


def test_no_pcmd_at_all_while_landing_landed_or_passive():
    """The issue: after Landing the dead-man streamed flag-0 PCMDs (about 16 per second) through
    LANDING and PASSIVE. Now: nothing once landing is asked for, nothing while the drone lands or
    stands, and nothing after a last hover (the daemon's release to PASSIVE)."""

    async def scenario(link, drone):
        pcmds = lambda: [c.args for c in drone.received if c.name == "ardrone3.Piloting.PCMD"]
        report_limits(drone, 2)  # hovering
        await drone.pump(0.2)
        assert link.health(Clock.now()).accepts_commands
        link.send(np.array([1.0, 0, 0, 0]), Clock.now())
        await drone.pump(0.4)  # commands stop: the dead-man hovers the drone
        assert pcmds()[0]["flag"] == 1 and len(pcmds()) >= 3 and pcmds()[-1]["flag"] == 0
        link.send(np.array([1.0, 0, 0, 0]), Clock.now())
        link.land(Clock.now())  # the daemon's LANDING: land once, then nothing
        await drone.pump(0.1)
        assert [c.name for c in drone.received].count("ardrone3.Piloting.Landing") == 1
        drone.send("ardrone3.PilotingState.FlyingStateChanged", state=4)  # landing
        drone.received.clear()
        await drone.pump(0.5)
        assert pcmds() == []
        drone.send("ardrone3.PilotingState.FlyingStateChanged", state=0)  # landed: the daemon goes PASSIVE
        await drone.pump(0.5)
        link.hover(Clock.now())  # a stray hover or command on the ground is not sent either
        link.send(np.array([0, 0, 0.5, 0]), Clock.now())
        await drone.pump(0.3)
        assert pcmds() == []
        assert link.health(Clock.now()).detail["pcmd_suppressed"] == 2
        # Flying again, the daemon holds (hover) and releases: after its last hover nothing is sent.
        drone.send("ardrone3.PilotingState.FlyingStateChanged", state=2)
        await drone.pump(0.1)
        link.send(np.array([1.0, 0, 0, 0]), Clock.now())
        link.hover(Clock.now())
        await drone.pump(0.5)
        assert [p["flag"] for p in pcmds()] == [1, 0]

    with_partial_drone(scenario)


def test_takeoff_and_landing_are_confirmed_or_reported_as_not_happening():
    async def scenario(link, drone):
        report_limits(drone, 0)  # landed
        await drone.pump(0.2)
        assert link.health(Clock.now()).detail["action"] is None
        ok, message = link.vehicle("takeoff", Clock.now())
        assert ok and "takeoff started" in message and "within 0.3 s" in message
        assert link.health(Clock.now()).detail["action"]["state"] == "running"
        ok, message = link.vehicle("takeoff", Clock.now())
        assert not ok and "still under way" in message
        await drone.pump(0.5)  # the drone acks TakeOff and stays landed
        assert [c.name for c in drone.received].count("ardrone3.Piloting.TakeOff") == 1
        action = link.health(Clock.now()).detail["action"]
        assert action["state"] == "failed" and "still reports landed 0.3 s after TakeOff" in action["message"]
        # Again, and this time the drone takes off: confirmed from FlyingStateChanged.
        assert link.vehicle("takeoff", Clock.now())[0]
        await drone.pump(0.1)
        drone.send("ardrone3.PilotingState.FlyingStateChanged", state=1)  # takingoff
        await drone.pump(0.1)
        assert link.health(Clock.now()).detail["action"] == {"state": "running", "message": "takeoff: taking off"}
        await drone.pump(0.4)  # under way: the confirmation timeout no longer applies
        drone.send("ardrone3.PilotingState.FlyingStateChanged", state=2)  # hovering
        await drone.pump(0.1)
        assert link.health(Clock.now()).detail["action"] == {"state": "done", "message": "takeoff: done, hovering"}
        # A landing the drone ignores, then one it flies.
        link.land(Clock.now())
        await drone.pump(0.5)
        action = link.health(Clock.now()).detail["action"]
        assert action["state"] == "failed" and "still reports hovering 0.3 s after Landing" in action["message"]
        link.land(Clock.now())
        await drone.pump(0.1)
        drone.send("ardrone3.PilotingState.FlyingStateChanged", state=4)
        await drone.pump(0.1)
        assert link.health(Clock.now()).detail["action"]["message"] == "land: landing"
        drone.send("ardrone3.PilotingState.FlyingStateChanged", state=0)
        await drone.pump(0.1)
        assert link.health(Clock.now()).detail["action"] == {"state": "done", "message": "land: done, landed"}

    with_partial_drone(scenario, action_timeout_ms=300)


def raw_command(net: ArNetwork, ids: tuple[int, int, int], args: bytes = b"") -> bytes:
    """A well-formed ARCommand frame with ids our table does not know, on the event buffer, numbered
    in the drone's own sequence there."""
    return Frame(FrameType.DATA_WITH_ACK, 126, net._next_seq(126), struct.pack("<BBH", *ids) + args).encode()


def test_alerts_battery_and_unknown_commands_are_counted_and_shown():
    async def scenario(link, drone):
        report_limits(drone, 2)
        drone.send("common.CommonState.BatteryStateChanged", battery_percent=42)
        drone.send("ardrone3.PilotingState.AlertStateChanged", state=4)  # low_battery
        # A sensor fault (common.CommonState.SensorsStatesListChanged) and the Wi-Fi signal (RSSI): not ours to fly on.
        drone.udp.sendto(raw_command(drone.net, (0, 5, 8), struct.pack("<iB", 0, 0)), drone.controller)
        drone.udp.sendto(raw_command(drone.net, (0, 5, 7), struct.pack("<h", -60)), drone.controller)
        await drone.pump(0.3)
        health = link.health(Clock.now())
        assert health.battery == Battery(remaining_pct=42.0)
        ((message),) = health.messages
        assert message.severity == "WARNING" and "low battery" in message.text
        assert health.detail["alerts"] == 1
        assert health.detail["unknown_commands"] == {"0.5.8": 1, "0.5.7": 1}
        assert health.as_dict()["battery"] == {"voltage_v": None, "remaining_pct": 42.0}
        for state in (3, 0, 5, 1, 2) * 3:  # critical battery, none, too much angle, user, cut out
            drone.send("ardrone3.PilotingState.AlertStateChanged", state=state)
        await drone.pump(0.5)
        health = link.health(Clock.now())
        assert len(health.messages) == 10 and health.detail["alerts"] == 16  # the last 10 kept
        assert [m.severity for m in health.messages[-4:]] == ["NOTICE", "CRITICAL", "CRITICAL", "CRITICAL"]
        assert health.messages[-1].text == "Bebop alert: motor cut out"
        assert health.messages[-4].text == "Bebop alert cleared"

    with_partial_drone(scenario)


def test_arsdk_frames_only_from_the_drones_address_and_handshake_port():
    async def scenario(link, drone):
        report_limits(drone, 0)
        await drone.pump(0.2)
        assert link.flying_state == "landed"
        # Another local process, on the drone's address but not its port, claims the drone is hovering.
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as hostile:
            hostile.bind(("127.0.0.1", 0))
            fake = ArNetwork("device")
            fake.send("ardrone3.PilotingState.FlyingStateChanged", 0.0, state=2)
            for datagram in fake.datagrams_to_send():
                hostile.sendto(datagram, drone.controller)
        await drone.pump(0.2)
        health = link.health(Clock.now())
        assert link.flying_state == "landed" and health.detail["foreign_datagrams"] == 1
        assert not health.accepts_commands

    with_partial_drone(scenario)


def test_the_pose_feed_survives_any_datagram_and_hears_only_its_source():
    """The issue: one datagram (`[` x 3000, or a yaw of 401 digits) ended the pose feed task; later valid
    poses were ignored. Now every bad datagram is counted, and only the configured source is heard."""
    pose_port = free_port(socket.SOCK_DGRAM)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as source, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
        source.bind(("127.0.0.1", 0))
        other.bind(("127.0.0.1", 0))
        cfg = config(free_port(), pose_feed=f"127.0.0.1:{pose_port}",
                     pose_source=f"127.0.0.1:{source.getsockname()[1]}", pose_max_age_ms=5000)
        pose = lambda x: json.dumps({"position": [x, 0.0, 1.0], "yaw": 0.5}).encode()

        async def scenario(link):
            await asyncio.sleep(0.2)  # the feed is bound (the drone is not there: no matter)
            for bad in (b"[" * 3000, b'{"position": [0, 0, 0], "yaw": 1' + b"0" * 400 + b"}",
                        b'{"position": [1e400, 0, 0], "yaw": 0}', b'{"position": {"x": 1}, "yaw": 0}', b"\xff" * 10,
                        json.dumps({"position": [0, 0, 0], "yaw": [1]}).encode(), b"7"):
                source.sendto(bad, ("127.0.0.1", pose_port))
            await asyncio.sleep(0.2)
            source.sendto(pose(1.0), ("127.0.0.1", pose_port))
            await wait_for(lambda: link._pose is not None, 1.0, "the valid pose after the bad ones")
            assert link._pose[0] == (1.0, 0.0, 1.0)
            other.sendto(pose(9.0), ("127.0.0.1", pose_port))  # right format, wrong sender
            await asyncio.sleep(0.2)
            detail = link.health(Clock.now()).detail
            assert link._pose[0] == (1.0, 0.0, 1.0)
            assert detail["pose_feed_malformed"] == 7 and detail["pose_feed_foreign"] == 1
            assert detail["position_source"] == "external"

        run_with_link(cfg, scenario, 10.0)


def test_pose_source_config():
    cfg = parse_config({"link": {"kind": "bebop", "pose_feed": "127.0.0.1:5700", "pose_source": "127.0.0.1:6000"}}).link
    assert cfg.pose_source == "127.0.0.1:6000"
    assert parse_config({"link": {"kind": "bebop", "pose_feed": "127.0.0.1:5700"}}).link.pose_source is None
    with pytest.raises(ConfigError, match="link.pose_source"):
        parse_config({"link": {"kind": "bebop", "pose_feed": "127.0.0.1:5700", "pose_source": "127.0.0.1:70000"}})
    with pytest.raises(ConfigError, match="pose_source"):  # a feed open to every host needs its sender named
        parse_config({"link": {"kind": "bebop", "pose_feed": "0.0.0.0:5700"}})


def test_the_simulated_bebops_battery_and_alerts_reach_the_status_and_a_refused_take_off_is_reported(landed_sim):
    sim = landed_sim

    async def scenario(link):
        await connected_and_landed(link, sim)
        assert link.health(Clock.now()).battery.remaining_pct == sim.bebop()["battery_percent"]
        assert sim.client.fault("vehicle", "battery", percent=5)["ok"]
        try:
            await wait_for(lambda: link.health(Clock.now()).messages, 2.0, "the alert")
            health = link.health(Clock.now())
            assert health.battery == Battery(remaining_pct=5.0)
            assert [(m.severity, m.text) for m in health.messages] == [("CRITICAL", "Bebop alert: critical battery")]
            ok, message = link.vehicle("takeoff", Clock.now())
            assert ok and "takeoff started" in message  # sent, acknowledged, and not flown
            await wait_for(lambda: link.health(Clock.now()).detail["action"]["state"] == "failed", 2.0, "the failure")
            assert "still reports landed 0.5 s after TakeOff" in link.health(Clock.now()).detail["action"]["message"]
            assert sim.bebop()["commands"]["ardrone3.Piloting.TakeOff"] >= 1 and sim.bebop()["flying_state"] == "landed"
        finally:
            sim.client.fault("vehicle", "battery", percent=100)
        await wait_for(lambda: link.health(Clock.now()).messages[-1].text == "Bebop alert cleared", 2.0, "cleared")

    run_with_link(config(sim.discovery_port, action_timeout_ms=500), scenario)


def test_flight_actions_follow_the_flying_state():
    takeoff = FlightAction("takeoff", "landed", 0.0, 1.0)
    takeoff.on_flying_state("landed")  # an AllStates repeat is no sign either way
    takeoff.poll(0.9)
    assert takeoff.running and "waiting for the Bebop to report taking off" in takeoff.message
    takeoff.on_flying_state("motor_ramping")
    takeoff.poll(5.0)  # under way: no timeout
    takeoff.on_flying_state("landed")  # it gave up
    assert takeoff.as_dict() == {"state": "failed", "message": "takeoff failed: the Bebop reports landed instead of taking off"}
    landing = FlightAction("land", "flying", 0.0, 1.0)
    landing.on_flying_state("emergency")
    assert landing.state == "failed" and "reports emergency" in landing.message
    unacked = FlightAction("land", "hovering", 0.0, 1.0)
    unacked.on_send_failed(4)
    assert unacked.message == "land failed: Landing not acknowledged after 4 tries"
    replaced = FlightAction("takeoff", "landed", 0.0, 1.0)
    replaced.cancel("land requested")
    replaced.poll(9.0)
    assert replaced.as_dict() == {"state": "cancelled", "message": "takeoff cancelled: land requested"}


@pytest.mark.parametrize("data, problem", [
    (b"[" * 3000, "not JSON"), (b'{"position": [0, 0, 0], "yaw": 1' + b"0" * 400 + b"}", "too large"),
    (b'{"position": [1e400, 0, 0], "yaw": 0}', "finite"), (b'{"position": [0, 0], "yaw": 0}', "3 numbers"),
    (b'{"position": [0, 0, true], "yaw": 0}', "3 numbers"), (b"\xff\xfe", "not JSON"), (b"[1, 2]", "JSON object"),
])
def test_parse_pose_names_what_is_wrong_with_any_datagram(data, problem):
    with pytest.raises(ValueError, match=problem):
        parse_pose(data)
    assert parse_pose(b'{"position": [1, 2.5, 0], "yaw": -3}') == ((1.0, 2.5, 0.0), -3.0)
