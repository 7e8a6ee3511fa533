"""`BebopLink`: a Parrot Bebop 2 over ARSDK3 as a follower.core.io.Link (no ROS, no Parrot SDK).

run(): the ARDiscovery handshake (retried with backoff), then ARNetworkAL over UDP: we ask for all
settings and states, start the video stream and write its SDP file, and read the drone's events.

Commands: every send() is one PCMD (flag 1) with roll, pitch, yaw and gaz as percentages of the
drone's own limits, which it reports in its settings events; until all three are known the link
refuses to engage. The signs come from the PCMD documentation in ardrone3.xml: pitch > 0 flies
forward, roll > 0 flies right, yaw > 0 turns clockwise, gaz > 0 climbs; our yaw frame has y to the
left and wz counter-clockwise, hence

    pitch = 100 atan(ax / g) / max_tilt      roll = -100 atan(ay / g) / max_tilt
    yaw   = -100 wz / max_rotation_speed     gaz  = 100 vz / max_vertical_speed

hover() is PCMD flag 0 with zeros. The dead-man is a thread, not a task, so that a blocked event loop
cannot stop it: once send()/hover() have been silent for deadman_ms (wall time), it sends hover
PCMDs every 50 ms (libARController's PCMD period) until they resume. A lock serialises every use of
the codec and the socket between the loop and that thread; the thread also resends unacknowledged
commands and pings the drone.

Odometry: SpeedChanged (north, east, down) becomes world ENU (x east, y north, z up) and, with the
yaw of AttitudeChanged (NED heading, clockwise from north: world yaw = pi/2 - heading), the yaw-frame
(vx, vy). The Bebop does not say when it measured, so a sample's time is its arrival minus
odometry_lag_ms. Position for the fence is dead reckoning of SpeedChanged from the take-off point
(x, y) with AltitudeChanged as z, as bebop_autonomy does; its world frame is ENU with the origin at
the take-off point, so express the fence box in that frame.

An external pose (motion capture) replaces dead reckoning when `pose_feed = "HOST:PORT"` is set: send
UDP datagrams of JSON {"position": [x, y, z], "yaw": rad} in the arena's world frame to that address
(one per pose, any rate). While the newest is younger than pose_max_age_ms, position and yaw are
those; when the feed stops, dead reckoning continues from the last pose, in the same frame.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import socket
import threading
import time
from pathlib import Path

import numpy as np

from follower.core.io import VEHICLE_ACTIONS, Connection, LinkHealth, OdometrySample
from follower.core.types import Odometry, wrap_angle, world_to_yaw, yaw_to_world
from follower.links.bebop.codec import Acknowledged, ArNetwork, CommandReceived, PongReceived, SendFailed
from follower.links.bebop.discovery import HandshakeError, HandshakeRequest, handshake

log = logging.getLogger(__name__)

G = 9.81
PCMD_PERIOD = 0.05  # s between dead-man hover PCMDs
PUMP_PERIOD = 0.02  # s between the thread's checks (dead-man, retries, pings)
PING_PERIOD = 1.0  # s
RECEIVE_POLL = 0.1  # s: how often the receive loops look at close()
BACKOFF_FIRST, BACKOFF_MAX = 0.5, 5.0  # s between handshake attempts
RECONNECT_AFTER_TIMEOUTS = 3  # silent for this many link timeouts: handshake again
ACCEPTING_STATES = ("hovering", "flying")
AIRBORNE_STATES = ("takingoff", "hovering", "flying", "landing", "emergency_landing")
MOTORS_STATES = ("motor_ramping", "usertakeoff", *AIRBORNE_STATES)


def pcmd_percent(command, max_tilt: float, max_rotation: float, max_vertical: float) -> tuple[int, int, int, int]:
    """(roll, pitch, yaw, gaz) in [-100, 100] for an (ax, ay, vz, wz) SI command in the yaw frame,
    given the drone's max tilt (rad), max rotation speed (rad/s) and max vertical speed (m/s)."""
    ax, ay, vz, wz = (float(v) for v in command)
    raw = (-math.atan(ay / G) / max_tilt, math.atan(ax / G) / max_tilt, -wz / max_rotation, vz / max_vertical)
    return tuple(int(round(max(-100.0, min(100.0, 100.0 * r)))) for r in raw)


def sdp_text(host: str, stream_port: int) -> str:
    """The SDP of the Bebop's H.264 RTP stream to our stream_port (what OpenCV/FFmpeg opens)."""
    return (f"v=0\no=- 0 0 IN IP4 {host}\ns=Bebop 2 front camera\nc=IN IP4 {host}\nt=0 0\n"
            f"m=video {stream_port} RTP/AVP 96\na=rtpmap:96 H264/90000\n")


class BebopLink:
    """See the module docstring. `config` has the fields of follower.config.BebopLink; `clock.now()`
    is the daemon's clock (odometry and health times); protocol timers use the monotonic wall clock."""

    def __init__(self, config, clock):
        self.config = config
        self.clock = clock
        self._wall = time.monotonic
        self._lock = threading.Lock()  # the codec and the socket: loop and dead-man thread
        self._stop = threading.Event()
        self._net: ArNetwork | None = None
        self._sock: socket.socket | None = None
        self._drone: tuple[str, int] | None = None
        self._drone_ip = config.host
        self._reason = "not started"
        self._last_receive: float | None = None
        self._last_command_wall: float | None = None
        self._last_deadman = 0.0
        self._last_ping = 0.0
        self._pcmd_seq = 0
        self._counts = {"handshakes": 0, "pcmd": 0, "deadman_pcmd": 0, "unscaled_commands": 0, "bad_values": 0,
                        "foreign_datagrams": 0, "pose_feed_malformed": 0}
        self._failures: list[str] = []
        self._rtt: float | None = None
        # What the drone told us.
        self.flying_state: str | None = None
        self.max_tilt: float | None = None  # rad
        self.max_rotation_speed: float | None = None  # rad/s
        self.max_vertical_speed: float | None = None  # m/s
        self._battery: int | None = None
        self._video: str | None = None
        self._bebop_yaw: float | None = None  # world yaw (ENU) from the Bebop's heading
        self._altitude: float | None = None
        self._latest: OdometrySample | None = None
        # Position: dead reckoning, re-anchored by the external pose.
        self._yaw_offset = 0.0  # external world yaw minus the Bebop's
        self._dr_xy = np.zeros(2)
        self._dr_v = np.zeros(2)
        self._dr_t: float | None = None
        self._pose: tuple[tuple[float, float, float], float, float] | None = None  # position, yaw, time

    # -- the Link contract -----------------------------------------------------------------------

    async def run(self) -> None:
        pump = threading.Thread(target=self._pump, name="bebop-deadman", daemon=True)
        pump.start()
        tasks = [asyncio.ensure_future(self._serve_pose_feed())] if self.config.pose_feed else []
        backoff = BACKOFF_FIRST
        try:
            while not self._stop.is_set():
                sock = None
                try:
                    sock = self._open_socket()
                    response = await handshake(
                        self.config.host, self.config.discovery_port,
                        HandshakeRequest(d2c_port=self.config.d2c_port, stream_port=self.config.stream_port,
                                         control_port=self.config.stream_control_port),
                        self.config.handshake_timeout_ms / 1000.0,
                    )
                except (HandshakeError, OSError) as exc:
                    if sock is not None:
                        sock.close()
                    self._reason = f"{exc} (retrying in {backoff:g} s)"
                    log.warning("%s", self._reason)
                    await self._sleep(backoff)
                    backoff = min(2.0 * backoff, BACKOFF_MAX)
                    continue
                backoff = BACKOFF_FIRST
                self._counts["handshakes"] += 1
                try:
                    await self._session(sock, response.c2d_port)
                finally:
                    with self._lock:
                        self._net = self._sock = None
                    sock.close()
        finally:
            self._stop.set()
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            pump.join(timeout=1.0)

    def latest(self) -> OdometrySample | None:
        return self._latest

    def health(self, now: float) -> LinkHealth:
        detail = self._detail(now)
        state = self.flying_state
        armed = None if state is None else state in MOTORS_STATES
        airborne = None if state is None else state in AIRBORNE_STATES
        if self._last_receive is None:
            return LinkHealth(Connection.CONNECTING, None, False, self._reason, state, armed, airborne, detail)
        age = now - self._last_receive
        if age > self.config.link_timeout_ms / 1000.0:
            reason = f"no data from the Bebop for {age:.1f} s"
            return LinkHealth(Connection.LOST, self._last_receive, False, reason, state, armed, airborne, detail)
        reason = self._refusal()
        return LinkHealth(Connection.CONNECTED, self._last_receive, not reason, reason, state, armed, airborne, detail)

    def send(self, command, now: float) -> None:
        u = np.asarray(command, dtype=np.float64).reshape(4)
        limits = (self.max_tilt, self.max_rotation_speed, self.max_vertical_speed)
        if None in limits or not np.all(np.isfinite(u)):
            self._counts["unscaled_commands"] += 1
            self._pcmd(0, 0, 0, 0, 0)  # a command we cannot express safely becomes a hover
            return
        self._pcmd(1, *pcmd_percent(u, *limits))

    def hover(self, now: float) -> None:
        self._pcmd(0, 0, 0, 0, 0)

    def land(self, now: float) -> None:
        self._command("ardrone3.Piloting.Landing")

    def vehicle(self, action: str, now: float) -> tuple[bool, str]:
        if action not in VEHICLE_ACTIONS:
            return False, f"unknown action {action!r}: one of {', '.join(VEHICLE_ACTIONS)}"
        if action in ("arm", "disarm"):
            return False, "the Bebop has no separate arming: its motors start with take-off and stop on landing"
        if action == "guided":
            return True, "the Bebop has no mode to enter: it obeys piloting commands whenever it hovers or flies"
        if self._net is None:
            return False, f"not connected to the Bebop ({self._reason})"
        if action == "emergency":
            self._command("ardrone3.Piloting.Emergency")
            return True, "emergency sent: the Bebop cuts its motors and falls"
        if self.flying_state != "landed":
            state = self.flying_state or "no flying state yet"
            return False, f"the Bebop takes off only when landed; it reports {state}"
        self._command("ardrone3.Piloting.TakeOff")
        return True, "take-off sent: the Bebop climbs to about 1 m and reports hovering"

    def close(self) -> None:
        self._stop.set()

    # -- sending (loop or dead-man thread) ---------------------------------------------------------

    def _pcmd(self, flag: int, roll: int, pitch: int, yaw: int, gaz: int, *, deadman: bool = False) -> None:
        wall = self._wall()
        with self._lock:
            if not deadman:
                self._last_command_wall = wall
            if self._net is None:
                return
            stamp = (self._pcmd_seq << 24) | (int(wall * 1000.0) & 0xFFFFFF)
            self._pcmd_seq = (self._pcmd_seq + 1) & 0xFF
            self._net.send("ardrone3.Piloting.PCMD", wall, flag=flag, roll=roll, pitch=pitch, yaw=yaw, gaz=gaz,
                           timestampAndSeqNum=stamp)
            self._counts["deadman_pcmd" if deadman else "pcmd"] += 1
            self._flush()

    def _command(self, name: str, **args) -> None:
        with self._lock:
            if self._net is not None:
                self._net.send(name, self._wall(), **args)
                self._flush()

    def _flush(self) -> None:
        """Write what the codec has queued; the caller holds the lock."""
        for datagram in self._net.datagrams_to_send():
            try:
                self._sock.sendto(datagram, self._drone)
            except OSError as exc:  # a full buffer or a vanished route: the codec's retries cover acked data
                self._net.counters["send_errors"] += 1
                self._net.last_problem = f"send: {exc}"

    def _pump(self) -> None:
        """The dead-man thread: hover PCMDs when commands stop, retries, pings."""
        deadman = self.config.deadman_ms / 1000.0
        while not self._stop.wait(PUMP_PERIOD):
            try:
                wall = self._wall()
                last = self._last_command_wall
                if last is not None and wall - last > deadman and wall - self._last_deadman >= PCMD_PERIOD:
                    self._last_deadman = wall
                    self._pcmd(0, 0, 0, 0, 0, deadman=True)
                with self._lock:
                    if self._net is None:
                        continue
                    for event in self._net.handle_timer(wall):
                        if isinstance(event, SendFailed):
                            failure = f"{event.name} not acknowledged after {event.tries} tries"
                            self._failures = [*self._failures[-4:], failure]
                    if wall - self._last_ping >= PING_PERIOD:
                        self._last_ping = wall
                        self._net.ping(wall)
                    self._flush()
            except Exception:  # the safety thread must outlive any bug: log it and keep going
                log.exception("bebop dead-man thread")

    # -- receiving -------------------------------------------------------------------------------

    def _open_socket(self) -> socket.socket:
        """The UDP socket for the drone's data, bound before the handshake (the drone sends right
        after it) on our address on the route to the drone. Also resolves the drone's address."""
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            probe.connect((self.config.host, self.config.discovery_port))  # picks a route; sends nothing
            local, self._drone_ip = probe.getsockname()[0], probe.getpeername()[0]
        finally:
            probe.close()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.bind((local, self.config.d2c_port))
        except OSError as exc:
            sock.close()
            raise OSError(exc.errno, f"cannot bind UDP {local}:{self.config.d2c_port}: {exc.strerror}") from None
        return sock

    async def _session(self, sock: socket.socket, c2d_port: int) -> None:
        loop = asyncio.get_running_loop()
        with self._lock:
            self._net, self._sock, self._drone = ArNetwork("controller"), sock, (self._drone_ip, c2d_port)
        self._reason = "handshake done; waiting for the Bebop's data"
        for name, args in (("common.Settings.AllSettings", {}), ("common.Common.AllStates", {}),
                           ("ardrone3.MediaStreaming.VideoEnable", {"enable": 1})):
            self._command(name, **args)
        self._write_sdp()
        silent_limit = RECONNECT_AFTER_TIMEOUTS * self.config.link_timeout_ms / 1000.0
        heard = self._wall()
        while not self._stop.is_set():
            try:
                async with asyncio.timeout(RECEIVE_POLL):
                    data, source = await loop.sock_recvfrom(sock, 65535)
            except TimeoutError:
                if self._wall() - heard > silent_limit:
                    self._reason = f"no data from the Bebop for {silent_limit:g} s: handshaking again"
                    return
                continue
            except OSError as exc:
                self._reason = f"receive failed ({exc}): handshaking again"
                return
            if source[0] != self._drone[0]:
                self._counts["foreign_datagrams"] += 1
                continue
            heard = self._wall()
            t = self.clock.now()
            with self._lock:
                events = self._net.feed(data, heard)
                self._flush()
            for event in events:
                if isinstance(event, CommandReceived):
                    self._last_receive = t
                    self._on_command(event.command, t)
                elif isinstance(event, PongReceived):
                    self._last_receive = t
                    self._rtt = event.rtt
                elif isinstance(event, Acknowledged):
                    self._last_receive = t

    def _on_command(self, command, t: float) -> None:
        a = command.args
        name = command.name.rsplit(".", 1)[1]
        if name == "SpeedChanged":
            self._on_speed(a["speedX"], a["speedY"], a["speedZ"], t)
        elif name == "AttitudeChanged":
            if self._finite(a["yaw"]):
                self._bebop_yaw = float(wrap_angle(math.pi / 2.0 - a["yaw"]))
        elif name == "AltitudeChanged":
            if self._finite(a["altitude"]):
                self._altitude = float(a["altitude"])
        elif name == "FlyingStateChanged":
            state = command.label("state")
            if self.flying_state == "landed" and state in ("takingoff", "motor_ramping") and self._pose is None:
                self._dr_xy[:] = 0.0  # dead reckoning starts at the take-off point
            self.flying_state = state
        elif name == "MaxTiltChanged":
            self.max_tilt = self._limit(a["current"], math.radians(1.0), math.radians(89.0), math.radians)
        elif name == "MaxRotationSpeedChanged":
            self.max_rotation_speed = self._limit(a["current"], math.radians(1.0), math.radians(1000.0), math.radians)
        elif name == "MaxVerticalSpeedChanged":
            self.max_vertical_speed = self._limit(a["current"], 0.05, 10.0, float)
        elif name == "BatteryStateChanged":
            self._battery = a["battery_percent"]
        elif name == "VideoEnableChanged":
            self._video = command.label("enabled")

    def _finite(self, value: float) -> bool:
        if math.isfinite(value):
            return True
        self._counts["bad_values"] += 1
        return False

    def _limit(self, value: float, low: float, high: float, to_si) -> float | None:
        """A setting in SI units, or None (not known) if it is not a plausible limit."""
        si = to_si(value) if math.isfinite(value) else math.nan
        if low <= si <= high:
            return si
        self._counts["bad_values"] += 1
        return None

    def _on_speed(self, north: float, east: float, down: float, t: float) -> None:
        if not all(map(self._finite, (north, east, down))) or self._bebop_yaw is None:
            return
        yaw = float(wrap_angle(self._bebop_yaw + self._yaw_offset))
        v_yaw = world_to_yaw(np.array([east, north]), self._bebop_yaw)
        v_xy = yaw_to_world(v_yaw, yaw)
        if self._dr_t is not None and self.flying_state in AIRBORNE_STATES:
            self._dr_xy += 0.5 * (self._dr_v + v_xy) * (t - self._dr_t)
        self._dr_v, self._dr_t = v_xy, t
        position = (float(self._dr_xy[0]), float(self._dr_xy[1]), float(self._altitude or 0.0))
        if self._pose is not None and t - self._pose[2] <= self.config.pose_max_age_ms / 1000.0:
            position = self._pose[0]
        odometry = Odometry(vx=float(v_yaw[0]), vy=float(v_yaw[1]), yaw=yaw, position=position,
                            velocity_world=(float(v_xy[0]), float(v_xy[1]), -float(down)))
        lag = self.config.odometry_lag_ms / 1000.0
        self._latest = OdometrySample(odometry, t - lag, received=t, landed=self.flying_state == "landed")

    async def _serve_pose_feed(self) -> None:
        host, port = self.config.pose_feed.rsplit(":", 1)
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        try:
            sock.bind((host, int(port)))
            while not self._stop.is_set():
                try:
                    async with asyncio.timeout(RECEIVE_POLL):
                        data, _ = await loop.sock_recvfrom(sock, 4096)
                except TimeoutError:
                    continue
                self._on_pose(data, self.clock.now())
        except OSError as exc:
            self._reason = f"external pose feed {self.config.pose_feed}: {exc}"
            log.error("%s", self._reason)
        finally:
            sock.close()

    def _on_pose(self, data: bytes, t: float) -> None:
        try:
            message = json.loads(data)
            position = tuple(float(v) for v in message["position"])
            yaw = float(message["yaw"])
            if len(position) != 3 or not all(map(math.isfinite, (*position, yaw))):
                raise ValueError("position must be 3 finite numbers and yaw finite")
        except (ValueError, TypeError, KeyError, UnicodeDecodeError) as exc:
            self._counts["pose_feed_malformed"] += 1
            log.debug("external pose dropped: %s", exc)
            return
        if self._bebop_yaw is not None:
            self._yaw_offset = float(wrap_angle(yaw - self._bebop_yaw))
        self._dr_xy[:] = position[:2]
        self._pose = (position, yaw, t)

    # -- reporting -------------------------------------------------------------------------------

    def _refusal(self) -> str:
        missing = [name for name, v in (("max tilt", self.max_tilt), ("max rotation speed", self.max_rotation_speed),
                                        ("max vertical speed", self.max_vertical_speed)) if v is None]
        if missing:
            return f"the Bebop has not reported its {', '.join(missing)}: commands cannot be scaled"
        if self.flying_state not in ACCEPTING_STATES:
            return f"the Bebop is {self.flying_state or 'in no reported state'}: it flies commands only when hovering or flying"
        return ""

    def _detail(self, now: float) -> dict:
        net = self._net
        pose_fresh = self._pose is not None and now - self._pose[2] <= self.config.pose_max_age_ms / 1000.0
        return {
            "battery_percent": self._battery,
            "max_tilt_deg": None if self.max_tilt is None else math.degrees(self.max_tilt),
            "max_rotation_speed_dps": None if self.max_rotation_speed is None else math.degrees(self.max_rotation_speed),
            "max_vertical_speed": self.max_vertical_speed,
            "video": self._video,
            "position_source": "external" if pose_fresh else "dead reckoning",
            "rtt_ms": None if self._rtt is None else 1000.0 * self._rtt,
            "send_failures": list(self._failures),
            **self._counts,
            "codec": dict(net.counters) if net is not None else {},
            "codec_last_problem": net.last_problem if net is not None else "",
        }

    def _write_sdp(self) -> None:
        path = self.config.sdp_path
        if path is None:
            return
        path = Path(path)
        try:
            tmp = path.with_name(path.name + ".partial")
            tmp.write_text(sdp_text(self.config.host, self.config.stream_port))
            os.replace(tmp, path)
        except OSError as exc:
            self._reason = f"cannot write the SDP file {path}: {exc.strerror}"
            log.error("%s", self._reason)

    async def _sleep(self, seconds: float) -> None:
        end = self._wall() + seconds
        while not self._stop.is_set() and self._wall() < end:
            await asyncio.sleep(min(RECEIVE_POLL, end - self._wall()))
