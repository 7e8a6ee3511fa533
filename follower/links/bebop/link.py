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

hover() is PCMD flag 0 with zeros. PCMDs go out only while the drone reports hovering or flying:
taking off, landing or landed, send() and hover() send nothing (counted as pcmd_suppressed), and
land() sends Landing once and no PCMD after it. The dead-man is follower.links.base's, a thread, not a
task, so that a blocked event loop cannot stop it: once a movement PCMD (flag 1) has been followed by
silence for deadman_ms, it sends hover PCMDs every 50 ms (libARController's PCMD period) until
commands resume, while the drone hovers or flies. After a hover the daemon meant to stop (HOLD
released to PASSIVE) and the drone holds its position on its own, so it stays silent. A lock
serialises every use of the codec and the socket between the loop and that thread; the thread also
resends unacknowledged commands, pings the drone and times out take-offs and landings. Every timer,
the protocol's and the dead-man's, runs on the one clock the link is given.

TakeOff and Landing are acknowledged whether or not the drone flies them, so each is followed
(follower.links.bebop.actions) until FlyingStateChanged confirms it, or reported failed when the drone
shows no sign of it within action_timeout_ms: health detail "action" {"state", "message"}.

Only frames from the drone's address and the c2d port it named in the handshake are read; others are
counted (foreign_datagrams). Commands we do not read are counted by their ids (unknown_commands);
AlertStateChanged becomes a LinkHealth message (the last 10), BatteryStateChanged LinkHealth.battery.

Odometry: SpeedChanged (north, east, down) becomes world ENU (x east, y north, z up) and, with the
yaw of AttitudeChanged (NED heading, clockwise from north: world yaw = pi/2 - heading), the yaw-frame
(vx, vy). The Bebop does not say when it measured, so a sample's time is its arrival minus
odometry_lag_ms. Position for the fence is dead reckoning of SpeedChanged from the take-off point
(x, y) with AltitudeChanged as z, as bebop_autonomy does; its world frame is ENU with the origin at
the take-off point, so express the fence box in that frame.

An external pose (motion capture) replaces dead reckoning when `pose_feed = "HOST:PORT"` is set: send
UDP datagrams of JSON {"position": [x, y, z], "yaw": rad} in the arena's world frame to that address
(one per pose, any rate). While the newest is younger than pose_max_age_ms, position and yaw are
those; when the feed stops, dead reckoning continues from the last pose, in the same frame. Only
datagrams from `pose_source` (HOST or HOST:PORT; by default the feed's own host) are heard, and any
datagram that is not such a pose is counted (pose_feed_malformed, pose_feed_foreign) and dropped.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import math
import os
import socket
from pathlib import Path

import numpy as np

from follower.core.io import Battery, Connection, LinkHealth, OdometrySample, VehicleMessage
from follower.core.types import Control, Odometry, wrap_angle, world_to_yaw, yaw_to_world
from follower.links.base import LinkBase
from follower.links.bebop.actions import FlightAction
from follower.links.bebop.codec import (
    Acknowledged,
    ArNetwork,
    CommandReceived,
    PongReceived,
    SendFailed,
    UnknownCommandReceived,
)
from follower.core.motion import GRAVITY as G
from follower.links.bebop.discovery import HandshakeError, HandshakeRequest, handshake

log = logging.getLogger(__name__)

PCMD_PERIOD = 0.05  # s between dead-man hover PCMDs
PUMP_PERIOD = 0.02  # s between the thread's checks (dead-man, retries, pings)
PING_PERIOD = 1.0  # s
RECEIVE_POLL = 0.1  # s: how often the receive loops look at close()
BACKOFF_FIRST, BACKOFF_MAX = 0.5, 5.0  # s between handshake attempts
RECONNECT_AFTER_TIMEOUTS = 3  # silent for this many link timeouts: handshake again
ACCEPTING_STATES = ("hovering", "flying")
AIRBORNE_STATES = ("takingoff", "hovering", "flying", "landing", "emergency_landing")
MOTORS_STATES = ("motor_ramping", "usertakeoff", *AIRBORNE_STATES)
# AlertStateChanged, as the operator reads it: (severity in MAVLink's names, text). "none" clears.
ALERTS = {"user": ("CRITICAL", "user emergency"), "cut_out": ("CRITICAL", "motor cut out"),
          "critical_battery": ("CRITICAL", "critical battery"), "low_battery": ("WARNING", "low battery"),
          "too_much_angle": ("CRITICAL", "too much angle")}
MESSAGES_KEPT = 10
UNKNOWN_IDS_KEPT = 32  # distinct unknown commands counted by their ids; more are counted as "other"


def pcmd_percent(control: Control, max_tilt: float, max_rotation: float, max_vertical: float) -> tuple[int, int, int, int]:
    """(roll, pitch, yaw, gaz) in [-100, 100] for a command in the yaw frame, given the drone's max
    tilt (rad), max rotation speed (rad/s) and max vertical speed (m/s)."""
    ax, ay, vz, wz = control.ax_mps2, control.ay_mps2, control.vz_mps, control.wz_radps
    raw = (-math.atan(ay / G) / max_tilt, math.atan(ax / G) / max_tilt, -wz / max_rotation, vz / max_vertical)
    return tuple(int(round(max(-100.0, min(100.0, 100.0 * r)))) for r in raw)


def sdp_text(host: str, stream_port: int) -> str:
    """The SDP of the Bebop's H.264 RTP stream to our stream_port (what OpenCV/FFmpeg opens)."""
    return (f"v=0\no=- 0 0 IN IP4 {host}\ns=Bebop 2 front camera\nc=IN IP4 {host}\nt=0 0\n"
            f"m=video {stream_port} RTP/AVP 96\na=rtpmap:96 H264/90000\n")


def parse_pose(data: bytes) -> tuple[tuple[float, float, float], float]:
    """((x, y, z), yaw) of one pose datagram, {"position": [x, y, z], "yaw": rad}; raises ValueError
    naming what is wrong, whatever the bytes (deep nesting and huge numbers included)."""
    try:
        message = json.loads(data)
    except (ValueError, RecursionError) as exc:  # not UTF-8 or not JSON; nested too deep
        raise ValueError(f"not JSON ({type(exc).__name__})") from None
    if not isinstance(message, dict):
        raise ValueError("not a JSON object")
    position, yaw = message.get("position"), message.get("yaw")
    numbers = [*position, yaw] if isinstance(position, list) and len(position) == 3 else None
    if numbers is None or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in numbers):
        raise ValueError("position must be a list of 3 numbers and yaw a number")
    try:
        x, y, z, yaw = (float(v) for v in numbers)
    except OverflowError:
        raise ValueError("a number too large for a float") from None
    if not all(map(math.isfinite, (x, y, z, yaw))):
        raise ValueError("position and yaw must be finite")
    return (x, y, z), yaw


_NO_ARMING = "the Bebop has no separate arming: its motors start with take-off and stop on landing"


class BebopLink(LinkBase):
    """See the module docstring. `config` has the fields of follower.config.BebopLink; `clock.now()`
    is the daemon's clock, which times everything (odometry, health, the protocol and the dead-man)."""

    NAME = "bebop"
    COUNTERS = ("handshakes", "pcmd", "pcmd_suppressed", "unscaled_commands", "bad_values", "foreign_datagrams",
                "pose_feed_malformed", "pose_feed_foreign", "alerts")
    WATCH_PERIOD = PUMP_PERIOD
    HOVER_PERIOD = PCMD_PERIOD
    DEADMAN_HOVERS = "deadman_pcmd"
    UNSUPPORTED = {"arm": _NO_ARMING, "disarm": _NO_ARMING}
    NOTHING_TO_DO = {"guided": "the Bebop has no mode to enter: it obeys piloting commands whenever it hovers or flies"}

    def __init__(self, config, clock):
        super().__init__(config, clock)  # its lock guards the codec and the socket: loop and dead-man thread
        self._net: ArNetwork | None = None
        self._sock: socket.socket | None = None
        self._drone: tuple[str, int] | None = None
        self._drone_ip = config.host
        self._reason = "not started"
        self._last_receive: float | None = None
        self._last_ping = -math.inf
        self._pcmd_seq = 0
        self._moving = False  # the daemon's last PCMD moved the drone (flag 1): the dead-man may hover it
        self._unknown: dict[str, int] = {}  # unknown commands by "project.class.command"
        self._action: FlightAction | None = None  # the last take-off or landing, as the drone confirms it
        self._failures: list[str] = []
        self._rtt: float | None = None
        # What the drone told us.
        self.flying_state: str | None = None
        self.max_tilt: float | None = None  # rad
        self.max_rotation_speed: float | None = None  # rad/s
        self.max_vertical_speed: float | None = None  # m/s
        self._battery: Battery | None = None
        self._alert = "none"
        self._messages: collections.deque[VehicleMessage] = collections.deque(maxlen=MESSAGES_KEPT)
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
        self._start_watching()
        tasks = [asyncio.ensure_future(self._serve_pose_feed())] if self.config.pose_feed else []
        backoff = BACKOFF_FIRST
        try:
            while not self._closing.is_set():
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
                self.counts.add("handshakes")
                try:
                    await self._session(sock, response.c2d_port)
                finally:
                    with self._lock:
                        self._net = self._sock = None
                    sock.close()
        finally:
            self._closing.set()
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self._stop_watching()

    def latest(self) -> OdometrySample | None:
        return self._latest

    def health(self, now: float) -> LinkHealth:
        detail = self._detail(now)
        state = self.flying_state
        armed = None if state is None else state in MOTORS_STATES
        airborne = None if state is None else state in AIRBORNE_STATES
        said = {"battery": self._battery, "messages": tuple(self._messages)}
        if self._last_receive is None:
            return LinkHealth(Connection.CONNECTING, None, False, self._reason, state, armed, airborne, detail, **said)
        age = now - self._last_receive
        if age > self.config.link_timeout_ms / 1000.0:
            reason = f"no data from the Bebop for {age:.1f} s"
            return LinkHealth(Connection.LOST, self._last_receive, False, reason, state, armed, airborne, detail, **said)
        reason = self._refusal()
        return LinkHealth(Connection.CONNECTED, self._last_receive, not reason, reason, state, armed, airborne, detail,
                          **said)

    def _send(self, control: Control | None, now: float) -> None:
        if not self._pcmd_acts():
            return
        limits = (self.max_tilt, self.max_rotation_speed, self.max_vertical_speed)
        if None in limits or control is None:
            self.counts.add("unscaled_commands")
            self._pcmd(0, 0, 0, 0, 0)  # a command we cannot express safely becomes a hover
            return
        self._pcmd(1, *pcmd_percent(control, *limits))

    def hover(self, now: float) -> None:
        if self._pcmd_acts():
            self._pcmd(0, 0, 0, 0, 0)

    def land(self, now: float) -> None:
        """Landing, once: nothing else is sent until the daemon commands again (a PCMD with positive
        gaz would cancel the landing, and on the ground there is nothing to hover)."""
        self._moving = False
        with self._lock:
            if self._action is not None and self._action.action == "land" and self._action.running:
                return
        self._start("land", "ardrone3.Piloting.Landing")

    def _act(self, action: str, now: float) -> tuple[bool, str]:
        if self._net is None:
            return False, f"not connected to the Bebop ({self._reason})"
        if action == "emergency":
            self._command("ardrone3.Piloting.Emergency")
            return True, "emergency sent: the Bebop cuts its motors and falls"
        with self._lock:
            if self._action is not None and self._action.running:
                return False, f"{action} refused: the {self._action.action} is still under way ({self._action.message})"
        if self.flying_state != "landed":
            state = self.flying_state or "no flying state yet"
            return False, f"the Bebop takes off only when landed; it reports {state}"
        self._start("takeoff", "ardrone3.Piloting.TakeOff")
        timeout = self.config.action_timeout_ms / 1000.0
        return True, (f"takeoff started: TakeOff sent; the Bebop must report taking off within {timeout:g} s "
                      "(status: link.action)")

    # -- sending (loop or dead-man thread) ---------------------------------------------------------

    def _pcmd_acts(self) -> bool:
        """Whether a PCMD from the daemon is sent: only while the drone hovers or flies. Landing, landed or
        taking off, none (nothing to hover, and positive gaz would cancel a landing)."""
        if self.flying_state in ACCEPTING_STATES:
            return True
        self.counts.add("pcmd_suppressed")
        self._moving = False
        return False

    def _pcmd(self, flag: int, roll: int, pitch: int, yaw: int, gaz: int, *, deadman: bool = False,
              now: float | None = None) -> bool:
        """Send one PCMD (at `now`, by default the clock's); whether it went out (not without a session).
        The dead-man's own (`deadman`) neither count as the daemon's commands nor move the drone."""
        now = self.clock.now() if now is None else now
        with self._lock:
            if not deadman:
                self.deadman.commanded(now)
                self._moving = flag == 1
            if self._net is None:
                return False
            stamp = (self._pcmd_seq << 24) | (int(now * 1000.0) & 0xFFFFFF)
            self._pcmd_seq = (self._pcmd_seq + 1) & 0xFF
            self._net.send("ardrone3.Piloting.PCMD", now, flag=flag, roll=roll, pitch=pitch, yaw=yaw, gaz=gaz,
                           timestampAndSeqNum=stamp)
            if not deadman:
                self.counts.add("pcmd")
            self._flush()
            return True

    def _command(self, name: str, **args) -> None:
        with self._lock:
            if self._net is not None:
                self._net.send(name, self.clock.now(), **args)
                self._flush()

    def _start(self, action: str, command: str) -> None:
        """Send a take-off or landing and follow it until the drone reports it done (or does not)."""
        with self._lock:
            if self._action is not None:
                self._action.cancel(f"{action} requested")
            self._action = FlightAction(action, self.flying_state, self.clock.now(),
                                        self.config.action_timeout_ms / 1000.0)
            log.info("%s", self._action.message)
        self._command(command)

    def _flush(self) -> None:
        """Write what the codec has queued; the caller holds the lock."""
        for datagram in self._net.datagrams_to_send():
            try:
                self._sock.sendto(datagram, self._drone)
            except OSError as exc:  # a full buffer or a vanished route: the codec's retries cover acked data
                self._net.counters["send_errors"] += 1
                self._net.last_problem = f"send: {exc}"

    # -- the dead-man and the protocol's timers (follower.links.base runs them in its thread) ----------

    def _deadman_may_hover(self, now: float) -> bool:
        """Only after a movement (flag 1), and only while the drone hovers or flies: after a hover, a
        landing or on the ground the daemon meant to stop (HOLD released to PASSIVE, LANDING)."""
        return self._moving and self.flying_state in ACCEPTING_STATES

    def _deadman_hover(self, now: float) -> bool:
        return self._pcmd(0, 0, 0, 0, 0, deadman=True, now=now)

    def _on_watch(self, now: float) -> None:
        """Retries, pings and the take-off's or landing's timeout."""
        with self._lock:
            action = self._action
            if action is not None:
                before = action.message
                action.poll(now)
                if action.message != before:
                    log.warning("%s", action.message)
            if self._net is None:
                return
            for event in self._net.handle_timer(now):
                if isinstance(event, SendFailed):
                    failure = f"{event.name} not acknowledged after {event.tries} tries"
                    self._failures = [*self._failures[-4:], failure]
                    if action is not None and event.name.endswith(("TakeOff", "Landing")):
                        action.on_send_failed(event.tries)
            if now - self._last_ping >= PING_PERIOD:
                self._last_ping = now
                self._net.ping(now)
            self._flush()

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
        heard = self.clock.now()
        while not self._closing.is_set():
            try:
                async with asyncio.timeout(RECEIVE_POLL):
                    data, source = await loop.sock_recvfrom(sock, 65535)
            except TimeoutError:
                if self.clock.now() - heard > silent_limit:
                    self._reason = f"no data from the Bebop for {silent_limit:g} s: handshaking again"
                    return
                continue
            except OSError as exc:
                self._reason = f"receive failed ({exc}): handshaking again"
                return
            if source != self._drone:  # the drone's address and the port it named in the handshake only
                self.counts.add("foreign_datagrams")
                continue
            heard = self.clock.now()
            t = self.clock.now()
            with self._lock:
                events = self._net.feed(data, heard)
                self._flush()
            for event in events:
                if isinstance(event, CommandReceived):
                    self._last_receive = t
                    self._on_command(event.command, t)
                elif isinstance(event, UnknownCommandReceived):
                    self._last_receive = t
                    self._on_unknown(event.ids)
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
            with self._lock:
                action = self._action
                if action is not None and action.running:
                    action.on_flying_state(state)
                    if not action.running:
                        (log.info if action.state == "done" else log.warning)("%s", action.message)
        elif name == "MaxTiltChanged":
            self.max_tilt = self._limit(a["current"], math.radians(1.0), math.radians(89.0), math.radians)
        elif name == "MaxRotationSpeedChanged":
            self.max_rotation_speed = self._limit(a["current"], math.radians(1.0), math.radians(1000.0), math.radians)
        elif name == "MaxVerticalSpeedChanged":
            self.max_vertical_speed = self._limit(a["current"], 0.05, 10.0, float)
        elif name == "BatteryStateChanged":
            if a["battery_percent"] <= 100:
                self._battery = Battery(remaining_pct=float(a["battery_percent"]))
            else:
                self.counts.add("bad_values")
        elif name == "AlertStateChanged":
            self._on_alert(command.label("state"), t)
        elif name == "VideoEnableChanged":
            self._video = command.label("enabled")

    def _on_alert(self, alert: str, t: float) -> None:
        self.counts.add("alerts")
        before, self._alert = self._alert, alert
        if alert == "none":
            if before != "none":
                self._messages.append(VehicleMessage(t, "NOTICE", "Bebop alert cleared"))
            return
        severity, text = ALERTS.get(alert, ("WARNING", alert))
        self._messages.append(VehicleMessage(t, severity, f"Bebop alert: {text}"))
        log.warning("Bebop alert: %s", text)

    def _on_unknown(self, ids: tuple[int, int, int]) -> None:
        key = ".".join(map(str, ids))
        if key not in self._unknown and len(self._unknown) >= UNKNOWN_IDS_KEPT:
            key = "other"
        self._unknown[key] = self._unknown.get(key, 0) + 1

    def _finite(self, value: float) -> bool:
        if math.isfinite(value):
            return True
        self.counts.add("bad_values")
        return False

    def _limit(self, value: float, low: float, high: float, to_si) -> float | None:
        """A setting in SI units, or None (not known) if it is not a plausible limit."""
        si = to_si(value) if math.isfinite(value) else math.nan
        if low <= si <= high:
            return si
        self.counts.add("bad_values")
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
        """Receive poses until close(). Any datagram is survived: a malformed one is counted and dropped, as
        is one from another sender than pose_source (by default the feed's own host)."""
        host, port = self.config.pose_feed.rsplit(":", 1)
        source_host, _, source_port = (self.config.pose_source or host).partition(":")
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        try:
            sock.bind((host, int(port)))
            source_ip = (await loop.getaddrinfo(source_host, None, family=socket.AF_INET))[0][4][0]
        except OSError as exc:
            sock.close()
            self._reason = f"external pose feed {self.config.pose_feed}: {exc}"
            log.error("%s", self._reason)
            return
        try:
            while not self._closing.is_set():
                try:
                    async with asyncio.timeout(RECEIVE_POLL):
                        data, sender = await loop.sock_recvfrom(sock, 4096)
                except TimeoutError:
                    continue
                except OSError as exc:  # an ICMP error surfacing on the socket: the next datagram is fine
                    log.debug("external pose feed: %s", exc)
                    continue
                if sender[0] != source_ip or (source_port and sender[1] != int(source_port)):
                    self.counts.add("pose_feed_foreign")
                    continue
                self._on_pose(data, self.clock.now())
        finally:
            sock.close()

    def _on_pose(self, data: bytes, t: float) -> None:
        try:
            position, yaw = parse_pose(data)
        except ValueError as exc:
            self.counts.add("pose_feed_malformed")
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
        with self._lock:
            action = self._action.as_dict() if self._action is not None else None
        return {
            "max_tilt_deg": None if self.max_tilt is None else math.degrees(self.max_tilt),
            "max_rotation_speed_dps": None if self.max_rotation_speed is None else math.degrees(self.max_rotation_speed),
            "max_vertical_speed": self.max_vertical_speed,
            "video": self._video,
            "position_source": "external" if pose_fresh else "dead reckoning",
            "rtt_ms": None if self._rtt is None else 1000.0 * self._rtt,
            "send_failures": list(self._failures),
            "action": action,
            "deadman": self.deadman.engaged,
            **self.counts.as_dict(),
            "unknown_commands": dict(self._unknown),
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
        end = self.clock.now() + seconds
        while not self._closing.is_set() and self.clock.now() < end:
            await asyncio.sleep(min(RECEIVE_POLL, end - self.clock.now()))
