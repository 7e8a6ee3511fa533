"""A camera for any MAVLink vehicle (`follower sim camera`): the simulated room and user, rendered from the
pose the vehicle itself reports, for autopilots that have no camera of their own (ArduPilot SITL, PX4 SIH).

It opens its own MAVLink connection to the vehicle (`--pose-from`: udpin where SITL's --out or a simulated
vehicle's --mirror sends, or udpout to a port the autopilot listens on), asks for ATTITUDE and
LOCAL_POSITION_NED at STREAM_HZ (MAV_CMD_SET_MESSAGE_INTERVAL; ArduPilot streams nothing unasked) and places
the drone of a `VehicleWorld` where they say it is: NED position to the world frame, heading to the world
yaw, roll and pitch to the tilt (the camera, stabilised as the simulated vehicles' own, stays level). The
world's time is the vehicle's (time_boot_ms), so a seed gives the same user, room and look as
`follower sim vehicle --seed` and the scripted user is where it is in that vehicle at the same vehicle time.
The frames go out as the simulated vehicles' do (follower.sim.vehicles.camera.CameraStream), and the side
channel (TruthServer) tells a test the user's true head pose against the drone pose received.

`PoseTelemetry` is sans-IO (datagrams in, datagrams out, host times as plain numbers); `PoseLink` is its
asyncio shell on a loopback UDP socket. The codec is pymavlink's, our own instance: nothing of the daemon's
link. Bad or missing telemetry never ends the camera: undecodable bytes and non-finite fields are counted
and dropped, the last pose is kept, and the frames rendered from a pose older than STALE_AFTER are counted
(`stale_frames` in the truth); before the first pose the drone stands at the simulated vehicles' start.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from follower.sim.vehicles.mavlink import bound_socket, parse_address
from follower.sim.vehicles.wire import finite, mavlink, ned_to_world, ned_yaw
from follower.core.types import wrap_angle
from follower.sim.vehicles.world import START, VehicleWorld

log = logging.getLogger(__name__)

# Our own place on the link: not the vehicle (1) nor the daemon (255), so that neither takes us for the other.
SYSTEM_ID = 200
COMPONENT_ID = mavlink.MAV_COMP_ID_CAMERA
STREAM_HZ = 50.0  # what we ask for; a faster or slightly slower rate someone else asked for is kept
STREAMS = (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
REQUEST_RETRY = 1.0  # s between requests for a stream that does not come at its rate
HEARTBEAT_PERIOD = 1.0  # s: ours, so that a vehicle we send to (udpout) knows we are there
MAX_AHEAD = 0.1  # s the world's time runs on (host clock) past the vehicle's last message; then it waits
STALE_AFTER = 0.2  # s: a frame from a pose older than this is counted as stale
RESTART_BACK = 1.0  # s: time_boot_ms going back more than this is a restarted vehicle
PERIOD = 0.05  # s between the shell's heartbeat and request checks
RATE_WINDOW = 50  # arrivals per stream over which its rate is measured


@dataclass(frozen=True)
class Pose:
    """The drone as the vehicle reported it, in the world frame (follower.sim: x east, y north, z up)."""

    time: float  # s: the vehicle's time (time_boot_ms) of the newest message in it
    position: np.ndarray
    velocity: np.ndarray
    yaw: float  # rad, world (counter-clockwise from x)
    tilt: np.ndarray  # rad (forward, left) in the yaw frame, as the drone model's
    wz: float  # rad/s, world
    received: float  # host monotonic time at which its newest message arrived


class PoseTelemetry:
    """The camera's end of a MAVLink link: feed it datagrams (`receive`), send what `outgoing` returns."""

    def __init__(self, rate_hz: float = STREAM_HZ):
        self.rate_hz = rate_hz
        self.mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self.vehicle: tuple[int, int] | None = None  # (system, component), bound by its first HEARTBEAT
        self.autopilot: str | None = None
        self.received: Counter = Counter()  # message type -> count (from the vehicle)
        self.malformed = 0  # undecodable bytes, datagrams or parts of them
        self.rejected = 0  # telemetry with non-finite fields: dropped, the last pose kept
        self.ignored = 0  # messages before the vehicle's HEARTBEAT, or from another system
        self.reordered = 0  # telemetry older than what we had: dropped
        self.restarts = 0  # the vehicle's clock went back (a restarted vehicle)
        self.requests: Counter = Counter()  # message id -> SET_MESSAGE_INTERVAL requests sent
        self.acks: deque = deque(maxlen=8)
        self._attitude: tuple[float, float, float, float, float] | None = None  # t, roll, pitch, yaw, yawspeed (NED)
        self._local: tuple[float, np.ndarray, np.ndarray] | None = None  # t, position, velocity (NED)
        self._clock: tuple[float, float] | None = None  # (vehicle time, host time) of the newest message
        self._received_at: float | None = None
        self._arrivals = {m: deque(maxlen=RATE_WINDOW) for m in STREAMS}
        self._last_message: float | None = None  # host time of the last message from the vehicle
        self._requested: dict[int, float] = {}
        self._next_heartbeat = -math.inf
        self._outbox: list = []

    # -- in ------------------------------------------------------------------------------------

    def receive(self, datagram: bytes, now: float) -> bool:
        """Decode one datagram; whether the pose changed. Bad bytes are dropped and counted."""
        parser = mavlink.MAVLink(None)  # one per datagram: a truncated message cannot swallow the next
        parser.robust_parsing = True
        try:
            messages = parser.parse_buffer(datagram) or []
        except Exception:  # pymavlink may raise on odd input despite robust parsing
            self.malformed += 1
            return False
        if parser.buf_len() > 0:
            self.malformed += 1
        changed = False
        for msg in messages:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.malformed += 1
            elif self._admit(msg):
                self.received[kind] += 1
                self._last_message = now
                changed |= self._on_message(kind, msg, now)
        return changed

    def _admit(self, msg) -> bool:
        if self.vehicle is None and msg.get_type() == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
            self.vehicle = (msg.get_srcSystem(), msg.get_srcComponent())
            entry = mavlink.enums["MAV_AUTOPILOT"].get(msg.autopilot)
            self.autopilot = entry.name if entry else str(msg.autopilot)
            log.info("vehicle: system %d, %s", self.vehicle[0], self.autopilot)
        if self.vehicle is None or msg.get_srcSystem() != self.vehicle[0]:
            self.ignored += 1
            return False
        return True

    def _on_message(self, kind: str, msg, now: float) -> bool:
        if kind == "COMMAND_ACK":
            if getattr(msg, "target_system", 0) in (0, SYSTEM_ID):
                self.acks.append({"command": msg.command, "result": msg.result})
            return False
        if kind == "ATTITUDE":
            values = (msg.roll, msg.pitch, msg.yaw, msg.yawspeed)
            if not finite(*values):
                self.rejected += 1
                return False
            t = self._vehicle_time(msg.time_boot_ms, self._attitude, now)
            if t is None:
                return False
            self._attitude = (t, *values)
        elif kind == "LOCAL_POSITION_NED":
            position, velocity = (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)
            if not finite(*position, *velocity):
                self.rejected += 1
                return False
            t = self._vehicle_time(msg.time_boot_ms, self._local, now)
            if t is None:
                return False
            self._local = (t, ned_to_world(position), ned_to_world(velocity))
        else:
            return False
        self._arrivals[msg.get_msgId()].append(now)
        self._received_at = now
        return True

    def _vehicle_time(self, time_boot_ms: int, last, now: float) -> float | None:
        """The vehicle time of a telemetry message, None for one older than the last of its kind; a
        clock gone back by more than RESTART_BACK is a restarted vehicle: what we knew is dropped."""
        t = time_boot_ms / 1000.0
        restarted = self._clock is not None and t < self._clock[0] - RESTART_BACK
        if restarted:
            self.restarts += 1
            log.warning("the vehicle's clock went back from %.1f s to %.1f s: a restart", self._clock[0], t)
            self._attitude = self._local = None
        elif last is not None and t < last[0]:
            self.reordered += 1
            return None
        if self._clock is None or t >= self._clock[0] or restarted:
            self._clock = (t, now)
        return t

    # -- what we know --------------------------------------------------------------------------

    def vehicle_time(self, now: float) -> float | None:
        """The vehicle's time at host time `now`: its last message's, run on by the host clock for at
        most MAX_AHEAD (a vehicle that goes quiet, as a simulator in lockstep does, stops the world)."""
        if self._clock is None:
            return None
        t, host = self._clock
        return t + min(max(0.0, now - host), MAX_AHEAD)

    def pose(self) -> Pose | None:
        """The newest pose, once both ATTITUDE and LOCAL_POSITION_NED have come."""
        if self._attitude is None or self._local is None:
            return None
        ta, roll, pitch, yaw, yawspeed = self._attitude
        tl, position, velocity = self._local
        return Pose(time=max(ta, tl), position=position, velocity=velocity, yaw=ned_yaw(yaw),
                    tilt=np.array([-pitch, -roll]), wz=-yawspeed, received=self._received_at)

    def rates(self) -> dict[str, float]:
        """Measured arrival rate (Hz) of each stream over its last RATE_WINDOW messages."""
        out = {}
        for msgid, times in self._arrivals.items():
            if len(times) >= 2 and times[-1] > times[0]:
                out[mavlink.mavlink_map[msgid].msgname] = round((len(times) - 1) / (times[-1] - times[0]), 2)
        return out

    # -- out -----------------------------------------------------------------------------------

    def outgoing(self, now: float) -> list[bytes]:
        """Datagrams to send now: our HEARTBEAT, and a request for each stream that is not flowing at its
        rate while other messages from the vehicle are (so a silent vehicle is not flooded)."""
        messages, self._outbox = self._outbox, []
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD
            messages.append(self.mav.heartbeat_encode(mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID,
                                                      0, 0, mavlink.MAV_STATE_ACTIVE))
        if self.vehicle is not None and self._last_message is not None:
            for msgid in STREAMS:
                times = self._arrivals[msgid]
                if times and self._last_message - times[-1] <= 3.0 / self.rate_hz:
                    continue
                if now - self._requested.get(msgid, -math.inf) < REQUEST_RETRY:
                    continue
                self._requested[msgid] = now
                self.requests[msgid] += 1
                messages.append(self.mav.command_long_encode(
                    *self.vehicle, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msgid, 1e6 / self.rate_hz, 0, 0, 0, 0, 0))
        out = []
        for msg in messages:
            out.append(msg.pack(self.mav))
            self.mav.seq = (self.mav.seq + 1) % 256
        return out


class PoseWorld(VehicleWorld):
    """A simulated vehicle's world (for a seed: the same user, look and room) whose drone is where the
    vehicle's telemetry says, on the vehicle's clock. Until the first pose it stands at the simulated
    vehicles' start, on the floor 1.5 m in front of the user, at time 0.

    The room's frame is the vehicle's local origin (NED to the world as follower.sim.vehicles.mavlink
    maps it, as in a simulated vehicle), or with `first_pose` one turned and shifted so that the first
    pose received is the simulated vehicles' start (x, y, heading), whatever the SITL's home and heading."""

    def __init__(self, telemetry: PoseTelemetry, seed: int = 0, *, user=None, renderer=None, clock=time.monotonic,
                 first_pose: bool = False):
        super().__init__(seed, user=user, renderer=renderer)
        self.telemetry = telemetry
        self.clock = clock  # the host clock the telemetry is fed on
        # The room frame from the vehicle's: (rotation, x shift, y shift); set by the first pose if asked.
        self.frame: tuple[float, float, float] | None = None if first_pose else (0.0, 0.0, 0.0)
        self.stale_frames = 0  # frames rendered from a pose older than STALE_AFTER
        self._t = 0.0
        self._restarts = 0
        self._stale = False

    def now(self) -> float:
        """The vehicle's time as the telemetry tells it; it never runs backwards but for a restart."""
        estimate = self.telemetry.vehicle_time(self.clock())
        if estimate is not None:
            if self.telemetry.restarts != self._restarts:
                self._restarts, self._t = self.telemetry.restarts, estimate
            else:
                self._t = max(self._t, estimate)
        return self._t

    def pose_received(self) -> None:
        """Record the new pose at its own time (the camera's history is then as fine as the telemetry)."""
        pose = self.telemetry.pose()
        if pose is not None and pose.time > self.flight.drone.state.t:
            self._place(pose.time, pose)

    def step_to(self, t: float) -> None:
        """The drone at world time t: the last pose, held (no physics)."""
        pose = self.telemetry.pose()
        if pose is None:
            return  # before the vehicle's first pose (or after its restart): where we were
        age = self.clock() - pose.received
        stale = age > STALE_AFTER
        self.stale_frames += stale
        if stale != self._stale:
            self._stale = stale
            if stale:
                log.warning("no pose from the vehicle for %.2f s: holding the last", age)
            else:
                log.info("pose from the vehicle again")
        if t != self.flight.drone.state.t:
            self._place(t, pose)

    def _place(self, t: float, pose: Pose) -> None:
        if self.frame is None:
            turn = float(wrap_angle(START[3] - pose.yaw))
            x, y = self._turn(turn, pose.position)
            self.frame = (turn, START[0] - x, START[1] - y)
            log.info("room placed by the first pose: turned %.1f deg", math.degrees(turn))
        turn, dx, dy = self.frame
        x, y = self._turn(turn, pose.position)
        position = np.array([x + dx, y + dy, pose.position[2]])
        velocity = np.array([*self._turn(turn, pose.velocity), pose.velocity[2]])
        self.flight.place(t, position, velocity, wrap_angle(pose.yaw + turn), pose.tilt, pose.wz)

    @staticmethod
    def _turn(angle: float, v) -> tuple[float, float]:
        c, s = math.cos(angle), math.sin(angle)
        return c * v[0] - s * v[1], s * v[0] + c * v[1]

    async def run(self) -> None:
        """Nothing to step: the telemetry moves the drone. Waits until close()."""
        await self._closed.wait()

    def truth(self) -> dict:
        truth = super().truth()
        for key in ("stalled", "command", "command_time", "motors", "on_ground"):  # a vehicle's, not ours
            truth.pop(key)
        pose = self.telemetry.pose()
        truth.update(pose_time=None if pose is None else pose.time,
                     pose_age=None if pose is None else self.clock() - pose.received,
                     stale_frames=self.stale_frames)
        return truth


class _Socket(asyncio.DatagramProtocol):
    def __init__(self, link: "PoseLink"):
        self.link = link
        self.transport = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.link.received(data, addr)

    def error_received(self, exc: Exception) -> None:
        log.debug("socket error: %s", exc)  # e.g. nobody listening on the udpout port yet


class PoseLink:
    """The telemetry on a loopback UDP socket, feeding the world; also the side channel's "protocol"
    (truth_extra, pilot). `address`: udpin:HOST:PORT (listen, answer the last sender) or udpout:HOST:PORT."""

    def __init__(self, world: PoseWorld, address: str):
        self.world = world
        self.telemetry = world.telemetry
        self.address = parse_address(address)
        self.peer = (self.address.host, self.address.port) if self.address.kind == "udpout" else None
        self.socket = bound_socket(self.address, f"--pose-from {self.address}")  # now: a busy address fails at start
        self._shell = _Socket(self)

    def received(self, data: bytes, addr) -> None:
        if self.address.kind == "udpin":
            self.peer = addr
        now = self.world.clock()
        if self.telemetry.receive(data, now):
            self.world.pose_received()
        self._send(self.telemetry.outgoing(now))

    def _send(self, datagrams: list[bytes]) -> None:
        if self.peer is None or self._shell.transport is None:
            return
        for data in datagrams:
            self._shell.transport.sendto(data, self.peer)

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(lambda: self._shell, sock=self.socket)
        try:
            while True:
                self._send(self.telemetry.outgoing(self.world.clock()))
                await asyncio.sleep(PERIOD)
        finally:
            transport.close()

    # -- the side channel ----------------------------------------------------------------------

    def truth_extra(self) -> dict:
        t = self.telemetry
        return {
            "pose_from": str(self.address),
            "vehicle": list(t.vehicle) if t.vehicle else None,
            "autopilot": t.autopilot,
            "received": dict(t.received),
            "rates": t.rates(),
            "requests": {str(k): v for k, v in t.requests.items()},
            "acks": list(t.acks),
            "malformed": t.malformed,
            "rejected": t.rejected,
            "ignored": t.ignored,
            "reordered": t.reordered,
            "restarts": t.restarts,
        }

    def pilot(self, mode: str) -> tuple[bool, str]:
        return False, "a camera has no pilot: ask the vehicle's own side channel"
