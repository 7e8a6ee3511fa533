"""What the simulated ArduPilot and PX4 vehicles share: the MAVLink side of an autopilot.

`MavlinkVehicle` is sans-IO: `receive(datagram, now)` feeds it bytes, `update(now)` runs the autopilot
(modes, timeouts, the loops that turn setpoints into the world's autopilot-level target) and
`outgoing(now)` returns the datagrams due (heartbeat, requested streams, acknowledgements), so a test
can drive it with plain numbers. `run()` is the thin asyncio shell around it on a loopback UDP socket.

Signing, as the autopilots do it: SETUP_SIGNING addressed to us installs its key (all zeros: signing
off). From then on everything we send is signed, and only frames signed with the key are acted on;
others are counted (`unsigned`). A vehicle with a key takes a new SETUP_SIGNING only signed with it.

The codec is pymavlink's generated MAVLink object, used directly: independent of the companion-side
adapter in follower.links.mavlink, so the two sides of the wire check each other.

Frames: MAVLink speaks NED with an FRD body. The world (follower.sim) is ENU-like, so, as REP-103 and
MAVROS map them, north = world y, east = world x, down = -z, and NED yaw = pi/2 - world yaw. The local
origin (the "EKF origin") is the world origin; GLOBAL_POSITION_INT places it at a fixed latitude.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import ipaddress
import logging
import math
import os
import socket
import struct
import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

os.environ["MAVLINK20"] = "1"
os.environ["MAVLINK_DIALECT"] = "ardupilotmega"
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from follower.core.types import wrap_angle, world_to_yaw, yaw_to_world  # noqa: E402
from follower.core.motion import GRAVITY as G  # noqa: E402
from follower.sim.drone import DroneParams  # noqa: E402

log = logging.getLogger(__name__)

SYSTEM_ID = 1
COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: skip the checks (arm or disarm in the air)
MAX_STREAM_HZ = 100.0  # faster requests are served at this rate (the process must keep up on 2 cores)
UPDATE_PERIOD = 0.01  # s between autopilot updates in run()
ORIGIN = (46.0110, 8.9580, 273.0)  # lat, lon (deg), altitude AMSL (m) of the local origin (Lugano)
EARTH_RADIUS = 6378137.0
LANDED_AFTER = 0.7  # s on the floor before the land detector says landed
POSITION_P = 1.0  # 1/s: position error -> velocity setpoint
YAW_P = 3.0  # 1/s: yaw error -> yaw rate
TAKEOFF_P = 2.0  # 1/s: height error -> climb rate at the end of a takeoff
BRAKED_SPEED = 0.2  # m/s: a holding mode latches its position once this slow
SETPOINT_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED,
                   mavlink.MAV_FRAME_BODY_OFFSET_NED)

# The airframe under a MAVLink autopilot: a quick attitude loop; the autopilot limits lean, speeds and
# rates itself, so the model's own limits are wide.
AIRFRAME = DroneParams(max_tilt=math.radians(70), tau_tilt=0.12, latency=0.02, tau_vz=0.3, vz_max=3.0,
                       tau_wz=0.12, wz_max=3.5)

RESULT_NAMES = {v: e.name for v, e in mavlink.enums["MAV_RESULT"].items()}

# Message ids a vehicle can stream, and the builder method of each.
STREAMS = {
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: "_sys_status",
    mavlink.MAVLINK_MSG_ID_ATTITUDE: "_attitude",
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "_attitude_quaternion",
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "_local_position_ned",
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "_global_position_int",
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "_extended_sys_state",
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: "_home_position",
}
POSITION_MESSAGES = {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                     mavlink.MAVLINK_MSG_ID_HOME_POSITION}
# Fault injection (`MavlinkVehicle.inject`, from the side channel): the odometry fault and its modes.
ODOMETRY_FAULT_MODES = ("stop", "freeze")
ODOMETRY_MESSAGES = (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
MAX_FAULT_S = 30.0
SIGNING_EPOCH = 1420070400  # 2015-01-01 UTC: signing timestamps count 10 us from here


# -- addresses ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Address:
    """`udpin:HOST:PORT` listens and answers the last sender; `udpout:HOST:PORT` sends there (SITL's --out)."""

    kind: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_address(text: str) -> Address:
    """A pymavlink-style connection string, loopback only; ValueError with the reason otherwise."""
    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in ("udpin", "udpout"):
        raise ValueError(f"{text!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    kind, host, port_text = parts
    host = "127.0.0.1" if host == "localhost" else host
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        raise ValueError(f"{text!r}: a simulated vehicle serves loopback only (127.0.0.1)")
    if not port_text.isdigit() or not (0 if kind == "udpin" else 1) <= int(port_text) <= 65535:
        raise ValueError(f"{text!r}: port must be a number in 1..65535 (0 for any, udpin only)")
    return Address(kind, host, int(port_text))


def bound_socket(address: Address, name: str | None = None) -> socket.socket:
    """A non-blocking UDP socket bound for `address` (udpin: its port; udpout: any port), or an OSError
    that names it (`name`, default the address)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setblocking(False)
        sock.bind((address.host, address.port if address.kind == "udpin" else 0))
    except OSError as exc:
        sock.close()
        raise OSError(f"{name or address}: {exc.strerror or exc}") from exc
    return sock


# -- frames and units -----------------------------------------------------------------------------


def world_to_ned(v) -> np.ndarray:
    """A world (x, y, z) vector in NED; the swap is its own inverse, so this also maps NED to world."""
    v = np.asarray(v, dtype=np.float64)
    return np.array([v[1], v[0], -v[2]])


ned_to_world = world_to_ned


def ned_yaw(world_yaw: float) -> float:
    """Heading in NED (clockwise from north) of a world yaw (counter-clockwise from x), and back."""
    return float(wrap_angle(math.pi / 2.0 - world_yaw))


def euler_from_quaternion(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a MAVLink quaternion (w, x, y, z), FRD body in NED."""
    w, x, y, z = (float(c) for c in q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> list[float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def tilt_accel(pitch: float, roll: float) -> np.ndarray:
    """The yaw-frame acceleration (forward, left) a level-flying copter gets at an FRD pitch and roll:
    nose down (negative pitch) accelerates forward, right wing down (positive roll) to the right."""
    return np.array([G * math.tan(-pitch), G * math.tan(-roll)])


def limit_lean(pitch: float, roll: float, max_lean: float) -> tuple[float, float]:
    """Scale (pitch, roll) so the total lean stays within max_lean, as the autopilots limit it."""
    lean = math.hypot(pitch, roll)
    if lean <= max_lean or lean == 0.0:
        return pitch, roll
    return pitch * max_lean / lean, roll * max_lean / lean


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


# -- parameters -----------------------------------------------------------------------------------

INT_TYPES = {mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT16,
             mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_UINT32, mavlink.MAV_PARAM_TYPE_INT32}


@dataclass
class Param:
    value: float
    type: int  # MAV_PARAM_TYPE_*


class _Parser(mavlink.MAVLink):
    """pymavlink's parser, with the signature checked before a stream's timestamp is recorded, as the
    autopilots' C library does (pymavlink records it first, so one forged frame with a far-future
    timestamp would make every genuine frame after it look replayed)."""

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
        expected = hashlib.sha256(self.signing.secret_key + msgbuf[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return False
        return super().check_signature(msgbuf, srcSystem, srcComponent)


# -- the loops an autopilot closes around the world's drone --------------------------------------


class VelocityLoop:
    """Horizontal velocity -> acceleration: PI (the integrator removes the airframe's drag error),
    limited in acceleration; the vehicle limits the tilt that results."""

    def __init__(self, kp: float = 2.0, ki: float = 1.0, a_max: float = 3.0, i_max: float = 1.0, kd: float = 0.0,
                 estimate_lag: float = 0.0):
        self.kp, self.ki, self.a_max, self.i_max, self.kd = kp, ki, a_max, i_max, kd
        self.estimate_lag = estimate_lag  # s: first-order lag of the velocity estimate the loop closes on
        self.integral = np.zeros(2)
        self.estimate: np.ndarray | None = None

    def reset(self) -> None:
        self.integral[:] = 0.0
        self.estimate = None

    def __call__(self, v_sp, v, dt: float) -> np.ndarray:
        v = np.asarray(v, dtype=np.float64)
        before = v if self.estimate is None else self.estimate
        if self.estimate is None or self.estimate_lag <= 0.0:
            self.estimate = v.copy()
        else:
            self.estimate = self.estimate + (v - self.estimate) * min(1.0, dt / self.estimate_lag)
        error = np.asarray(v_sp, dtype=np.float64) - self.estimate
        self.integral = np.clip(self.integral + self.ki * error * dt, -self.i_max, self.i_max)
        a = self.kp * error + self.integral
        if self.kd and dt > 0.0:
            a = a - self.kd * (self.estimate - before) / dt
        norm = float(np.linalg.norm(a))
        return a * (self.a_max / norm) if norm > self.a_max else a


# -- the vehicle ----------------------------------------------------------------------------------


class MavlinkVehicle:
    """One autopilot (system 1, component 1) on one MAVLink link. Subclasses give the autopilot's
    modes, parameters, commands and `control()`; this class does the protocol and the bookkeeping."""

    AUTOPILOT: int
    NAME: str
    START_MODE: str
    PARAMS: dict[str, tuple[float, int]]
    DEFAULT_STREAMS: dict[int, float] = {}  # msgid -> Hz before anyone asks
    HEARTBEAT_ON_MODE_CHANGE = False  # PX4 reports a new mode in its next 1 Hz HEARTBEAT only
    FIRMWARE: tuple[int, int, int]
    CAPABILITIES: int
    # What the autopilot answers to a refused arm, disarm in the air, mode change, interval or request for a
    # message it does not have, and under which command id it acknowledges a SET_MODE message.
    ARM_REFUSED: int
    DISARM_REFUSED: int
    MODE_REFUSED: int
    UNKNOWN_STREAM_RESULT: int
    UNKNOWN_MESSAGE_RESULT: int
    SET_MODE_ACK_COMMAND: int

    def __init__(self, world, listen: str, *, ekf_origin_delay: float = 0.0, params: dict | None = None,
                 clock_rate: float = 1.0, spool_up: float = 0.0, signing_key: bytes | None = None):
        self.world = world
        self.address = parse_address(listen)
        if not (math.isfinite(ekf_origin_delay) and ekf_origin_delay >= 0.0):
            raise ValueError(f"ekf_origin_delay must be a non-negative number of seconds, not {ekf_origin_delay!r}")
        if not (math.isfinite(clock_rate) and 0.5 <= clock_rate <= 2.0):
            raise ValueError(f"clock_rate must be a number in [0.5, 2], not {clock_rate!r}")
        if not (math.isfinite(spool_up) and 0.0 <= spool_up <= 30.0):
            raise ValueError(f"spool_up must be a number of seconds in [0, 30], not {spool_up!r}")
        self.ekf_origin_delay = float(ekf_origin_delay)
        # The vehicle's clock (time_boot_ms, TIMESYNC) against the world's: a simulator in lockstep on a
        # loaded host runs slow (PX4 SIH ran at 0.990-0.994 of the wall clock).
        self.clock_rate = float(clock_rate)
        self.spool_up = float(spool_up)  # s after arming before the motors lift (ArduCopter SITL: 3.3 s)
        self.params = {name: Param(float(value), kind) for name, (value, kind) in self.PARAMS.items()}
        for name, value in (params or {}).items():
            if name not in self.params:
                raise ValueError(f"{self.NAME} has no simulated parameter {name!r} (known: {', '.join(self.params)})")
            self.params[name].value = float(value)
        self.mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        if signing_key is not None:  # as if installed by SETUP_SIGNING before this run (autopilots keep it)
            if len(signing_key) != 32:
                raise ValueError(f"a signing key has 32 bytes, not {len(signing_key)}")
            self.mav.signing.secret_key, self.mav.signing.sign_outgoing = bytes(signing_key), True
            self.mav.signing.timestamp = int((time.time() - SIGNING_EPOCH) * 100_000)  # 10 us since 2015
        self.socket = bound_socket(self.address)  # now, so a bad or busy address fails at construction

        self.mode = self.START_MODE
        self.armed = False
        self.armed_at = -math.inf
        self.home: np.ndarray | None = None  # where it first knew its position, then where it was armed
        self.landed = world.on_ground
        self.flew = False  # airborne since it was armed
        self._idle_since: float | None = None
        self.velocity_loop = VelocityLoop()
        self.reset_loops()
        self._ground_since: float | None = 0.0 if self.landed else None
        self._last_update: float | None = None

        self.intervals: dict[int, float] = {m: 1.0 / hz for m, hz in self.DEFAULT_STREAMS.items()}
        self._due: dict[int, float] = dict.fromkeys(self.intervals, 0.0)
        self._next_heartbeat = 0.0
        self._outbox: list = []

        self.received: Counter = Counter()  # message type -> count
        self.commands: Counter = Counter()  # MAV_CMD id -> count
        self.requests: Counter = Counter()  # message id asked for with MAV_CMD_REQUEST_MESSAGE -> count
        self.malformed = 0  # undecodable bytes (bad CRC, truncated, garbage), datagrams or parts of them
        self.rejected = 0  # decoded but unusable (non-finite fields, unknown enum values, bad lengths)
        self.acks: deque = deque(maxlen=32)
        self.statustexts: deque = deque(maxlen=16)
        self.param_misses: Counter = Counter()
        self.unsigned = 0  # frames dropped because signing is on and they were not signed with its key
        self.setpoint: dict | None = None  # the last setpoint message, as received
        self.setpoint_time: float | None = None
        self.odometry_fault: dict | None = None  # see inject(): mode, until, and the frozen messages
        self.handlers = {
            "HEARTBEAT": lambda msg, now: None,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "SETUP_SIGNING": self._on_setup_signing,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
            "SET_ATTITUDE_TARGET": self._on_setpoint,
        }

    # -- the autopilot, for subclasses -------------------------------------------------------------

    def mode_refusal(self, name: str, now: float) -> str | None:
        """Why the autopilot will not switch to `name` now (a STATUSTEXT), or None."""
        raise NotImplementedError

    def arm_refusal(self, now: float) -> str | None:
        raise NotImplementedError

    def enter_mode(self, name: str, now: float) -> None:
        """Reset what the new mode starts from."""

    def control(self, now: float, dt: float) -> np.ndarray:
        """The world's autopilot-level target (ax, ay, vz, wz) for this instant, in the yaw frame."""
        raise NotImplementedError

    def setpoint_received(self, msg, now: float) -> None:
        raise NotImplementedError

    def custom_mode(self) -> int:
        raise NotImplementedError

    def base_mode(self) -> int:
        raise NotImplementedError

    def mode_from_command(self, custom: float, sub: float) -> str | None:
        """The mode DO_SET_MODE's param2 (custom mode) and param3 (sub mode) name, or None."""
        raise NotImplementedError

    def mode_from_custom(self, custom_mode: int) -> str | None:
        """The mode a HEARTBEAT / SET_MODE custom_mode names, or None."""
        raise NotImplementedError

    def takeoff(self, params: list[float], now: float) -> int:
        raise NotImplementedError

    def land(self, now: float) -> int:
        raise NotImplementedError

    def param_to_wire(self, p: Param) -> float:
        return p.value

    def param_from_wire(self, value: float, kind: int) -> float:
        return value

    def in_failsafe(self) -> bool:
        return False

    def auto_disarm_delay(self) -> float:
        """Seconds armed on the floor, not asked to climb, before the autopilot disarms by itself."""
        raise NotImplementedError

    # -- loops the autopilots share ----------------------------------------------------------------

    def reset_loops(self) -> None:
        """Start the mode's loops from where the vehicle is: position latched once it has braked."""
        self.velocity_loop.reset()
        self.hold_xy: np.ndarray | None = None
        self.hold_z = float(self.state.position[2])

    def hold_velocity(self) -> np.ndarray:
        """World horizontal velocity setpoint that brakes, then holds the point where it stopped."""
        s = self.state
        if self.hold_xy is None:
            if float(np.linalg.norm(s.velocity[:2])) > BRAKED_SPEED:
                return np.zeros(2)
            self.hold_xy = s.position[:2].copy()
        return POSITION_P * (self.hold_xy - s.position[:2])

    def climb_to(self, z: float, up: float, down: float) -> float:
        return float(np.clip(POSITION_P * (z - self.state.position[2]), -down, up))

    def take_off_to(self, z: float, speed: float) -> float:
        """Climb rate of a takeoff: `speed`, slowing down on the last metre so it does not overshoot."""
        return float(np.clip(TAKEOFF_P * (z - self.state.position[2]), 0.2, speed))

    def yaw_rate_to(self, world_yaw: float, limit: float) -> float:
        return float(np.clip(YAW_P * wrap_angle(world_yaw - self.state.yaw), -limit, limit))

    def command_accel(self, a_world, vz: float, wz: float, max_lean: float) -> np.ndarray:
        """The world's target for a world-frame horizontal acceleration, the lean it takes limited."""
        ax, ay = world_to_yaw(np.asarray(a_world, dtype=np.float64), self.state.yaw)
        pitch, roll = limit_lean(-math.atan(ax / G), -math.atan(ay / G), max_lean)
        return np.array([*tilt_accel(pitch, roll), vz, wz])

    def command_velocity(self, v_world, dt: float, vz: float, wz: float, max_lean: float) -> np.ndarray:
        return self.command_accel(self.velocity_loop(v_world, self.state.velocity[:2], dt), vz, wz, max_lean)

    def command_tilt(self, pitch: float, roll: float, vz: float, wz: float, max_lean: float) -> np.ndarray:
        """The world's target for an FRD pitch and roll (a = g tan(tilt) in the yaw frame)."""
        return np.array([*tilt_accel(*limit_lean(pitch, roll, max_lean)), vz, wz])

    def setpoint_world(self, msg) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
        """SET_POSITION_TARGET_LOCAL_NED in the world frame: position, velocity, acceleration (NaN where
        the type mask ignores an axis), yaw (world) and yaw rate (world, counter-clockwise), NaN if ignored.
        ValueError for a frame the autopilots do not take."""
        mask, frame = msg.type_mask, msg.coordinate_frame
        if frame not in SETPOINT_FRAMES:
            raise ValueError(f"coordinate frame {frame} not supported")

        def pick(values, first_bit):
            return np.array([np.nan if mask & (first_bit << i) else float(v) for i, v in enumerate(values)])

        pos = ned_to_world(pick((msg.x, msg.y, msg.z), 1))
        vel = ned_to_world(pick((msg.vx, msg.vy, msg.vz), 8))
        acc = ned_to_world(pick((msg.afx, msg.afy, msg.afz), 64))
        body = frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
        s = self.state
        if mask & 1024:
            yaw = math.nan
        else:  # body frames give it relative to the heading (clockwise)
            yaw = float(wrap_angle(s.yaw - msg.yaw)) if body else ned_yaw(float(msg.yaw))
        yaw_rate = math.nan if mask & 2048 else -float(msg.yaw_rate)
        if body:
            # x forward, y right of the heading; after the NED swap the arrays hold (right, forward, up).
            for v in (vel, acc) if frame == mavlink.MAV_FRAME_BODY_NED else (pos, vel, acc):
                v[:2] = yaw_to_world(np.array([v[1], -v[0]]), s.yaw)
        if frame in (mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
            pos = pos + s.position
        return pos, vel, acc, yaw, yaw_rate

    # -- state -------------------------------------------------------------------------------------

    @property
    def state(self):
        return self.world.flight.drone.state

    def has_position(self, now: float) -> bool:
        return now >= self.ekf_origin_delay

    @property
    def airborne(self) -> bool:
        return not self.landed

    def clock(self) -> float:
        """The vehicle's time: that of its last update (tests may drive it on their own clock)."""
        return self._last_update if self._last_update is not None else self.world.now()

    def param(self, name: str) -> float:
        return self.params[name].value

    def set_mode(self, name: str, now: float) -> tuple[bool, str]:
        """Switch modes if the autopilot allows it: (done, why not)."""
        reason = self.mode_refusal(name, now)
        if reason is not None:
            self.statustext(reason, mavlink.MAV_SEVERITY_WARNING)
            return False, reason
        if name != self.mode:
            self.mode = name
            self.enter_mode(name, now)
            if self.HEARTBEAT_ON_MODE_CHANGE:
                self._outbox.append(self._heartbeat())
        return True, f"mode {name}"

    def arm(self, now: float, force: bool) -> int:
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        reason = None if force else self.arm_refusal(now)
        if reason is not None:
            self.statustext(reason, mavlink.MAV_SEVERITY_CRITICAL)
            return self.ARM_REFUSED
        self.armed, self.flew, self._idle_since, self.armed_at = True, False, None, now
        self.home = self.state.position.copy()
        self.world.motors = True
        self.enter_mode(self.mode, now)  # the mode's targets start from where it is armed
        return mavlink.MAV_RESULT_ACCEPTED

    def disarm(self, now: float, force: bool = False, reason: str = "") -> int:
        if self.airborne and self.armed and not force:
            self.statustext("Disarming denied: not landed", mavlink.MAV_SEVERITY_CRITICAL)
            return self.DISARM_REFUSED
        if self.armed and reason:
            self.statustext(reason, mavlink.MAV_SEVERITY_INFO)
        self.armed = False
        self.world.motors = False
        return mavlink.MAV_RESULT_ACCEPTED

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.statustexts.append(text)
        self._outbox.append(self.mav.statustext_encode(severity, text.encode()[:50]))

    # -- sans-IO interface -------------------------------------------------------------------------

    def receive(self, datagram: bytes, now: float) -> None:
        """Decode one datagram and act on every message in it; bad bytes are dropped and counted."""
        parser = _Parser(None)  # one per datagram: a truncated message cannot swallow the next
        parser.robust_parsing = True
        parser.signing = self.mav.signing  # one signing state (key, stream timestamps) for the link
        try:
            messages = parser.parse_buffer(datagram) or []
        except Exception:  # pymavlink may raise on odd input despite robust parsing
            self.malformed += 1
            return
        if parser.buf_len() > 0:
            self.malformed += 1  # a message cut short at the end of the datagram
        for msg in messages:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                if self.signing and "signature" in getattr(msg, "reason", ""):
                    self.unsigned += 1
                else:
                    self.malformed += 1
                continue
            self.received[kind] += 1
            handler = self.handlers.get(kind)
            if handler is None or not self._for_us(msg):
                continue
            try:
                handler(msg, now)
            except ValueError as exc:  # a value no autopilot would accept: drop it
                self.rejected += 1
                log.debug("%s dropped: %s", kind, exc)
            except Exception:  # our bug: say so, and keep serving
                self.rejected += 1
                log.exception("%s from %s dropped", kind, msg.get_srcSystem())

    @property
    def signing(self) -> bool:
        return self.mav.signing.secret_key is not None

    def _on_setup_signing(self, msg, now: float) -> None:
        if msg.target_system != SYSTEM_ID or msg.target_component not in (0, COMPONENT_ID):
            return
        key = bytes(msg.secret_key)
        signing = self.mav.signing
        if not any(key):
            signing.secret_key, signing.sign_outgoing = None, False
            log.info("signing off")
            return
        signing.secret_key, signing.sign_outgoing = key, True
        signing.timestamp = max(signing.timestamp, int(msg.initial_timestamp))
        signing.stream_timestamps.clear()
        log.info("signing on")

    def update(self, now: float) -> None:
        """Run the autopilot up to `now`: land detection, automatic disarm, the modes' loops."""
        dt = 0.0 if self._last_update is None else now - self._last_update
        if self._last_update is not None and dt <= 0.0:
            return
        self._last_update = now
        on_ground = self.world.on_ground
        if not on_ground:
            self._ground_since = None
            self.landed = False
        elif self._ground_since is None:
            self._ground_since = now
        elif now - self._ground_since >= LANDED_AFTER:
            self.landed = True
        if self.home is None and self.has_position(now):
            self.home = self.state.position.copy()  # home is where it first knew its position (reset at arming)
        if not self.armed:
            self.world.command(np.zeros(4))
            return
        self.flew = self.flew or not on_ground
        if now - self.armed_at < self.spool_up:  # the motors are spooling up: no lift yet
            self.world.command(np.zeros(4))
            return
        u = self.control(now, dt)
        self.world.command(u)
        delay = self.auto_disarm_delay()
        if not self.landed or u[2] > 0.0:  # flying, or asked to climb off the floor
            self._idle_since = None
        elif self._idle_since is None:
            self._idle_since = now
        elif now - self._idle_since >= delay:
            self.disarm(now, reason="Disarming: landed")

    def outgoing(self, now: float) -> list[bytes]:
        """Datagrams to send now: queued replies, then the heartbeat and the streams that are due."""
        messages, self._outbox = self._outbox, []
        if now >= self._next_heartbeat:
            self._next_heartbeat = max(self._next_heartbeat + 1.0, now + 0.5)
            messages.append(self._heartbeat())
        for msgid, interval in self.intervals.items():
            if now < self._due[msgid]:
                continue
            # Next due on the interval's grid, so the mean rate is exact; after a stall, start afresh.
            self._due[msgid] = self._due[msgid] + interval if self._due[msgid] + interval > now else now + interval
            msg = self.message(msgid, now)
            if msg is not None:
                messages.append(msg)
        return [self._pack(m) for m in messages]

    def next_due(self) -> float:
        """World time of the next heartbeat or stream message."""
        return min([self._next_heartbeat, *self._due.values()])

    def message(self, msgid: int, now: float):
        """The message `msgid` as it stands now, or None if the vehicle has nothing to say (no position)."""
        fault = self.odometry_fault
        if fault is not None and now >= fault["until"]:
            fault = self.odometry_fault = None
        if fault is not None:
            if fault["mode"] == "stop" and msgid in POSITION_MESSAGES:
                return None
            if fault["mode"] == "freeze" and msgid in fault["frozen"]:
                return fault["frozen"][msgid]
        if msgid in POSITION_MESSAGES and not self.has_position(now):
            return None
        if msgid == mavlink.MAVLINK_MSG_ID_HOME_POSITION and self.home is None:
            return None
        return getattr(self, STREAMS[msgid])(now)

    def _pack(self, msg) -> bytes:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    @staticmethod
    def _for_us(msg) -> bool:
        target = getattr(msg, "target_system", 0)
        return target in (0, SYSTEM_ID)

    # -- telemetry ---------------------------------------------------------------------------------

    def _boot_ms(self, now: float) -> int:
        return int(self.clock_rate * now * 1000.0) & 0xFFFFFFFF

    def _heartbeat(self):
        if self.in_failsafe():
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, self.AUTOPILOT, self.base_mode(),
                                         self.custom_mode(), status)

    def _euler(self) -> tuple[float, float, float]:
        s = self.state
        return -float(s.tilt[1]), -float(s.tilt[0]), ned_yaw(s.yaw)

    def _attitude(self, now: float):
        roll, pitch, yaw = self._euler()
        return self.mav.attitude_encode(self._boot_ms(now), roll, pitch, yaw, 0.0, 0.0, -float(self.state.wz))

    def _attitude_quaternion(self, now: float):
        q = quaternion_from_euler(*self._euler())
        return self.mav.attitude_quaternion_encode(self._boot_ms(now), *q, 0.0, 0.0, -float(self.state.wz))

    def _local_position_ned(self, now: float):
        p, v = world_to_ned(self.state.position), world_to_ned(self.state.velocity)
        return self.mav.local_position_ned_encode(self._boot_ms(now), *p, *v)

    @staticmethod
    def _lat_lon(position) -> tuple[int, int]:
        north, east, _ = world_to_ned(position)
        lat = ORIGIN[0] + math.degrees(north / EARTH_RADIUS)
        lon = ORIGIN[1] + math.degrees(east / (EARTH_RADIUS * math.cos(math.radians(ORIGIN[0]))))
        return int(round(lat * 1e7)), int(round(lon * 1e7))

    def _global_position_int(self, now: float):
        s = self.state
        lat, lon = self._lat_lon(s.position)
        home_z = self.home[2] if self.home is not None else 0.0
        v = world_to_ned(s.velocity) * 100.0
        heading = int(round(math.degrees(ned_yaw(s.yaw)) * 100.0)) % 36000
        return self.mav.global_position_int_encode(
            self._boot_ms(now), lat, lon, int(round((ORIGIN[2] + s.position[2]) * 1000.0)),
            int(round((s.position[2] - home_z) * 1000.0)), *(int(round(c)) for c in v), heading)

    def _home_position(self, now: float):
        lat, lon = self._lat_lon(self.home)
        x, y, z = world_to_ned(self.home)
        return self.mav.home_position_encode(lat, lon, int(round((ORIGIN[2] + self.home[2]) * 1000.0)),
                                             x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(now * 1e6))

    def _sys_status(self, now: float):
        sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
        if self.has_position(now):
            sensors |= mavlink.MAV_SYS_STATUS_AHRS
        return self.mav.sys_status_encode(sensors, sensors, sensors, 200, 16200, 500 if self.armed else 20, 95,
                                          0, 0, 0, 0, 0, 0)

    def _landed_state(self) -> int:
        if not self.armed or (self.landed and self.world.on_ground):
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        return mavlink.MAV_LANDED_STATE_LANDING if self.mode == "LAND" else mavlink.MAV_LANDED_STATE_IN_AIR

    def _extended_sys_state(self, now: float):
        return self.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, self._landed_state())

    def _autopilot_version(self):
        major, minor, patch = self.FIRMWARE
        version = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
        return self.mav.autopilot_version_encode(self.CAPABILITIES, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                 0, 0, 0x5EA1_F011_0E00_0001)

    # -- messages in -------------------------------------------------------------------------------

    def _on_command_long(self, msg, now: float) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(msg, msg.command, params, now)

    def _on_command_int(self, msg, now: float) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._command(msg, msg.command, params, now)

    def _command(self, msg, command: int, params: list[float], now: float) -> None:
        if getattr(msg, "target_component", 0) not in (0, COMPONENT_ID):
            return
        self.commands[command] += 1
        result = self.command(command, params, now)
        self._ack(msg, command, result)

    def _ack(self, msg, command: int, result: int) -> None:
        self.acks.append({"command": command, "result": RESULT_NAMES.get(result, str(result))})
        self._outbox.append(self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                        msg.get_srcComponent()))

    def command(self, command: int, p: list[float], now: float) -> int:
        """Run one MAV_CMD; the MAV_RESULT to acknowledge."""
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p[0], p[1], now)
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            self.requests[str(int(p[0])) if finite(p[0]) else "nan"] += 1
            return self._request_message(p[0], now)
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._outbox.append(self._autopilot_version())
            return mavlink.MAV_RESULT_ACCEPTED
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return mavlink.MAV_RESULT_DENIED
            force = finite(p[1]) and int(p[1]) == FORCE_MAGIC  # NaN: unset (MAVSDK's way with PX4)
            return self.arm(now, force) if p[0] == 1.0 else self.disarm(now, force)
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            return self._do_set_mode(p[0], p[1], p[2], now)
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self.takeoff(p, now)
        if command == mavlink.MAV_CMD_NAV_LAND:
            return self.land(now)
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _do_set_mode(self, base: float, custom: float, sub: float, now: float) -> int:
        sub = sub if finite(sub) else 0.0  # NaN: no sub mode
        if not finite(base, custom):
            return mavlink.MAV_RESULT_DENIED
        if not int(base) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return self._switch_to(self.mode_from_command(custom, sub), now)

    def _switch_to(self, name: str | None, now: float) -> int:
        if name is None:
            self.statustext("Unknown flight mode", mavlink.MAV_SEVERITY_WARNING)
            return self.MODE_REFUSED
        ok, _ = self.set_mode(name, now)
        return mavlink.MAV_RESULT_ACCEPTED if ok else self.MODE_REFUSED

    def _on_set_mode(self, msg, now: float) -> None:
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            result = self._switch_to(self.mode_from_custom(msg.custom_mode), now)
        self._ack(msg, self.SET_MODE_ACK_COMMAND, result)

    def _set_interval(self, msgid: float, interval_us: float, now: float) -> int:
        if not finite(msgid, interval_us):
            return mavlink.MAV_RESULT_DENIED
        msgid = int(msgid)
        if msgid not in STREAMS:
            self.statustext(f"No stream for mavlink id ({msgid})", mavlink.MAV_SEVERITY_INFO)
            return self.UNKNOWN_STREAM_RESULT
        if interval_us == 0:  # the autopilot's default rate
            hz = self.DEFAULT_STREAMS.get(msgid, 0.0)
            interval = 1.0 / hz if hz > 0 else None
        elif interval_us < 0:
            interval = None
        else:
            interval = max(interval_us * 1e-6, 1.0 / MAX_STREAM_HZ)
        if interval is None:
            self.intervals.pop(msgid, None)
            self._due.pop(msgid, None)
        else:
            self.intervals[msgid] = interval
            self._due[msgid] = now
        return mavlink.MAV_RESULT_ACCEPTED

    def _request_message(self, msgid: float, now: float) -> int:
        if not finite(msgid):
            return mavlink.MAV_RESULT_DENIED
        msgid = int(msgid)
        if msgid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._outbox.append(self._autopilot_version())
            return mavlink.MAV_RESULT_ACCEPTED
        if msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self._outbox.append(self._heartbeat())
            return mavlink.MAV_RESULT_ACCEPTED
        if msgid not in STREAMS:
            return self.UNKNOWN_MESSAGE_RESULT
        msg = self.message(msgid, now)
        if msg is None:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # e.g. no position yet
        self._outbox.append(msg)
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_timesync(self, msg, now: float) -> None:
        if msg.tc1 == 0:  # a request: answer with our clock
            self._outbox.append(self.mav.timesync_encode(int(self.clock_rate * now * 1e9), msg.ts1))

    def _on_setpoint(self, msg, now: float) -> None:
        self.setpoint = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
        self.setpoint["type"] = msg.get_type()
        self.setpoint_time = now
        self.world.received(self.setpoint["type"], self.setpoint)
        self.setpoint_received(msg, now)

    # -- parameters --------------------------------------------------------------------------------

    def _param_value(self, name: str):
        index = list(self.params).index(name)
        p = self.params[name]
        return self.mav.param_value_encode(name.encode(), self.param_to_wire(p), p.type, len(self.params), index)

    def _on_param_request_list(self, msg, now: float) -> None:
        self._outbox.extend(self._param_value(name) for name in self.params)

    @staticmethod
    def _param_name(raw) -> str:
        return (raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)).rstrip("\x00")

    def _on_param_request_read(self, msg, now: float) -> None:
        names = list(self.params)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._outbox.append(self._param_value(names[msg.param_index]))
            return
        name = self._param_name(msg.param_id)
        if name in self.params:
            self._outbox.append(self._param_value(name))
        else:
            self.param_misses[name] += 1  # the real autopilots stay silent about unknown names

    def _on_param_set(self, msg, now: float) -> None:
        name = self._param_name(msg.param_id)
        p = self.params.get(name)
        if p is None:
            self.param_misses[name] += 1
            return
        value = self.param_from_wire(msg.param_value, p.type)
        if not math.isfinite(value):
            self.rejected += 1
        else:
            p.value = float(round(value)) if p.type in INT_TYPES else value
        self._outbox.append(self._param_value(name))  # the answer carries the value now in force

    # -- what tests and the pilot see --------------------------------------------------------------

    def truth_extra(self) -> dict:
        return {
            "autopilot": self.NAME,
            "mode": self.mode,
            "armed": self.armed,
            "landed": self.landed,
            "received": dict(self.received),
            "commands": {str(k): v for k, v in self.commands.items()},
            "requests": dict(self.requests),
            "acks": list(self.acks),
            "malformed": self.malformed,
            "rejected": self.rejected,
            "signing": self.signing,
            "unsigned": self.unsigned,
            "setpoint": self.setpoint,
            "setpoint_time": self.setpoint_time,
            "streams": {str(m): round(1.0 / i, 3) for m, i in self.intervals.items()},
            "statustext": list(self.statustexts),
            "params": {name: p.value for name, p in self.params.items()},
            "param_misses": dict(self.param_misses),
            "odometry_fault": None if self.odometry_fault is None else
            {k: v for k, v in self.odometry_fault.items() if k != "frozen"},
        }

    def pilot(self, mode: str) -> tuple[bool, str]:
        """The simulated pilot's RC mode switch: the mode changes at once if the autopilot allows it."""
        name = self.mode_alias(mode.strip().upper())
        if name is None:
            return False, f"{self.NAME} has no mode {mode!r}"
        return self.set_mode(name, self.clock())

    def mode_alias(self, name: str) -> str | None:
        raise NotImplementedError

    def inject(self, fault: str, request: dict) -> tuple[bool, str]:
        """A fault for the hardware-in-the-loop tests (the side channel's "fault" request); it ends by itself.

        "freeze_odometry", {"seconds": S, "mode": "stop" | "freeze"}:
        - "stop" (default): the estimator loses its position for S seconds: no LOCAL_POSITION_NED (nor
          GLOBAL_POSITION_INT, HOME_POSITION), while ATTITUDE goes on. This is what both real autopilots
          do with a failed or stuck estimator: ArduPilot sends LOCAL_POSITION_NED only while the EKF gives a
          position (stamped with the time of sending, never replayed), PX4 only on a new estimator output.
        - "freeze": ATTITUDE and LOCAL_POSITION_NED keep streaming at their rates with the contents and
          time_boot_ms they had at the onset, as a wedged bridge or a stuck estimator that republishes its
          last output would; only their time stamps show the daemon that they are old.
        """
        if fault != "freeze_odometry":
            return False, f"unknown vehicle fault {fault!r}; one of freeze_odometry"
        seconds, mode = request.get("seconds", 1.0), request.get("mode", "stop")
        if not isinstance(seconds, (int, float)) or isinstance(seconds, bool) or not 0 < seconds <= MAX_FAULT_S:
            return False, f"seconds must be a number in (0, {MAX_FAULT_S:g}], got {seconds!r}"
        if mode not in ODOMETRY_FAULT_MODES:
            return False, f"mode must be one of {', '.join(ODOMETRY_FAULT_MODES)}, got {mode!r}"
        now = self.world.now()
        frozen = {m: self.message(m, now) for m in ODOMETRY_MESSAGES} if mode == "freeze" else {}
        self.odometry_fault = {"mode": mode, "since": now, "until": now + float(seconds),
                               "frozen": {m: msg for m, msg in frozen.items() if msg is not None}}
        log.info("vehicle fault: odometry %s for %g s", mode, seconds)
        return True, f"odometry {'stopped' if mode == 'stop' else 'frozen'} for {seconds:g} s"

    # -- asyncio shell -----------------------------------------------------------------------------

    async def run(self, mirrors: tuple[str, ...] = ()) -> None:
        """Serve the link on its UDP socket until cancelled. Each of `mirrors` (udpout:HOST:PORT) is a
        second endpoint, as a real autopilot has several (SITL's --out, PX4's 14550 and 14540): it gets
        every datagram the vehicle sends, and what it sends back is handled like any other datagram."""
        loop = asyncio.get_running_loop()
        endpoints: list[_Datagrams] = []
        shell = _Datagrams(self, endpoints, answer_last_sender=self.address.kind == "udpin")
        if self.address.kind == "udpout":
            shell.peer = (self.address.host, self.address.port)
        transports = [(await loop.create_datagram_endpoint(lambda: shell, sock=self.socket))[0]]
        try:
            for text in mirrors:
                mirror = parse_mirror(text)
                endpoint = _Datagrams(self, endpoints, peer=(mirror.host, mirror.port))
                transport, _ = await loop.create_datagram_endpoint(lambda e=endpoint: e, local_addr=(mirror.host, 0))
                transports.append(transport)
            while True:
                now = self.world.now()
                self.update(now)
                shell.send_everywhere(self.outgoing(now))
                wake = min(self.next_due(), now + UPDATE_PERIOD)
                await asyncio.sleep(max(0.0, wake - self.world.now()))
        finally:
            for transport in transports:
                transport.close()

    def close(self) -> None:
        """Release the socket of a vehicle that is not run (run() closes its own when it ends)."""
        self.socket.close()


class _Datagrams(asyncio.DatagramProtocol):
    """One of the vehicle's sockets: hands datagrams to the vehicle and sends its replies at once, to
    every endpoint of the vehicle (`endpoints`, shared by the main link and its mirrors)."""

    def __init__(self, vehicle: MavlinkVehicle, endpoints: list, *, peer: tuple[str, int] | None = None,
                 answer_last_sender: bool = False):
        self.vehicle = vehicle
        self.endpoints = endpoints
        endpoints.append(self)
        self.peer = peer
        self.transport: asyncio.DatagramTransport | None = None
        self._answer_last_sender = answer_last_sender

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        if self._answer_last_sender:
            self.peer = addr
        now = self.vehicle.world.now()
        self.vehicle.receive(data, now)
        self.send_everywhere(self.vehicle.outgoing(now))

    def error_received(self, exc: Exception) -> None:
        log.debug("socket error: %s", exc)  # e.g. nobody listening on the udpout port yet

    def send_everywhere(self, datagrams: list[bytes]) -> None:
        for endpoint in self.endpoints:
            endpoint.send_all(datagrams)

    def send_all(self, datagrams: list[bytes]) -> None:
        if self.peer is None or self.transport is None:
            return  # udpin before anyone has spoken: nobody to talk to
        for data in datagrams:
            self.transport.sendto(data, self.peer)


def parse_mirror(text: str) -> Address:
    """A mirror endpoint: udpout:HOST:PORT on loopback; ValueError with the reason otherwise."""
    address = parse_address(text)
    if address.kind != "udpout":
        raise ValueError(f"{text!r}: a mirror sends to its peer: udpout:127.0.0.1:PORT")
    return address


def param_int_bytewise(value: float) -> float:
    """PX4's encoding of an integer parameter: its int32 bytes in the float field."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def param_int_from_bytewise(value: float) -> float:
    return float(struct.unpack("<i", struct.pack("<f", value))[0])

