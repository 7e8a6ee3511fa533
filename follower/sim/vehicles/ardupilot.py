"""A simulated ArduCopter (4.x) on MAVLink 2, behaving as real ArduCopter SITL did (docs/vehicles.md).

- Nothing but HEARTBEAT (and answers) until a stream is asked for (SET_MESSAGE_INTERVAL, REQUEST_MESSAGE,
  or the older REQUEST_DATA_STREAM); no position messages before the EKF has its origin.
- GUIDED_NOGPS flies SET_ATTITUDE_TARGET: the attitude (type_mask 7) or all three body rates (mask 128);
  thrust is a climb rate (0.5 holds, up to WPNAV_SPEED_UP, down to WPNAV_SPEED_DN) unless GUID_OPTIONS
  bit 3 makes it thrust; a mask using only some body rates, or ignoring thrust, resets guided control.
  After GUID_TIMEOUT without a target it levels and holds altitude, still in GUIDED_NOGPS.
- GUIDED also flies SET_POSITION_TARGET_LOCAL_NED (position, velocity or acceleration; with yaw ignored it
  faces its travel), and takes off on MAV_CMD_NAV_TAKEOFF; velocity targets time out after GUID_TIMEOUT.
- LOITER, POSHOLD and BRAKE hold position, ALT_HOLD and STABILIZE (sticks centred) level and hold height;
  LAND descends at LAND_SPEED and disarms on the floor. Armed on the floor, it disarms after DISARM_DELAY.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.mavutil import mode_mapping_acm

from follower.sim.vehicles.guidance import POSITION_P, limit_lean
from follower.sim.vehicles.mavlink import AIRFRAME, MavlinkVehicle
from follower.sim.vehicles.wire import euler_from_quaternion, finite, mavlink, ned_yaw

MODES = {name: number for number, name in mode_mapping_acm.items()}
SIMULATED = ("STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "LAND", "POSHOLD", "BRAKE", "GUIDED_NOGPS")
NEEDS_POSITION = ("GUIDED", "LOITER", "POSHOLD", "BRAKE")
ARMABLE = ("STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "POSHOLD", "GUIDED_NOGPS")
GUIDED_ENABLED = ("GUIDED", "LOITER", "POSHOLD", "BRAKE")  # base_mode's guided flag (ArduCopter's list)

# REQUEST_DATA_STREAM groups (MAV_DATA_STREAM_*) and the messages of each that this vehicle has.
DATA_STREAMS = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (mavlink.MAVLINK_MSG_ID_SYS_STATUS,
                                              mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE),
    mavlink.MAV_DATA_STREAM_POSITION: (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                       mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    mavlink.MAV_DATA_STREAM_EXTRA1: (mavlink.MAVLINK_MSG_ID_ATTITUDE,),
}

THRUST_IS_THRUST = 8  # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET's thrust is thrust, not a climb rate
THRUST_CLIMB_GAIN = 10.0  # m/s per unit of thrust above hover (raw thrust)
TAKEOFF_REACHED = 0.1  # m below the target altitude counts as there
FACE_TRAVEL_SPEED = 0.5  # m/s: slower than this, auto yaw holds the heading

INT8, INT16, INT32, REAL32 = mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_REAL32


class SimArduCopter(MavlinkVehicle):
    AUTOPILOT = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    NAME = "ardupilot"
    HEARTBEAT_ON_MODE_CHANGE = True  # Copter::set_mode sends one at once
    START_MODE = "STABILIZE"
    FIRMWARE = (4, 6, 2)
    CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
                    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
    ARM_REFUSED = mavlink.MAV_RESULT_FAILED
    DISARM_REFUSED = mavlink.MAV_RESULT_FAILED
    MODE_REFUSED = mavlink.MAV_RESULT_FAILED
    UNKNOWN_STREAM_RESULT = mavlink.MAV_RESULT_DENIED
    UNKNOWN_MESSAGE_RESULT = mavlink.MAV_RESULT_FAILED
    SET_MODE_ACK_COMMAND = mavlink.MAVLINK_MSG_ID_SET_MODE  # ArduPilot acks SET_MODE under its message id
    # Real defaults (ArduCopter 4.x), in ArduPilot's units.
    PARAMS = {
        "ANGLE_MAX": (3000, INT16),  # cdeg, lean limit
        "GUID_TIMEOUT": (3.0, REAL32),  # s without a target before guided control stops
        "GUID_OPTIONS": (0, INT32),
        "FS_GCS_ENABLE": (0, INT8),  # ground-station failsafe: 0 off (its SITL default)
        "WPNAV_SPEED": (1000.0, REAL32),  # cm/s horizontal
        "WPNAV_SPEED_UP": (250.0, REAL32),  # cm/s
        "WPNAV_SPEED_DN": (150.0, REAL32),  # cm/s
        "WPNAV_ACCEL": (250.0, REAL32),  # cm/s^2
        "LAND_SPEED": (50, INT16),  # cm/s, final descent
        "DISARM_DELAY": (10, INT16),  # s
        "MOT_THST_HOVER": (0.35, REAL32),
    }

    drone_params = AIRFRAME

    def __init__(self, world, listen: str, **options):
        self.guided = "hold"  # GUIDED's sub-mode: hold, takeoff, position, velocity, accel, angle
        self.target: dict = {}
        self.target_time = -math.inf
        self.guided_resets = 0
        super().__init__(world, listen, **options)
        self.handlers["REQUEST_DATA_STREAM"] = self._on_request_data_stream

    # -- modes -------------------------------------------------------------------------------------

    def custom_mode(self) -> int:
        return MODES[self.mode]

    def base_mode(self) -> int:
        flags = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                 | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if self.mode in GUIDED_ENABLED:
            flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def mode_from_command(self, custom: float, sub: float) -> str | None:
        return mode_mapping_acm.get(int(custom))

    def mode_from_custom(self, custom_mode: int) -> str | None:
        return mode_mapping_acm.get(custom_mode)

    def mode_alias(self, name: str) -> str | None:
        return name if name in MODES else None

    def mode_refusal(self, name: str, now: float) -> str | None:
        if name not in SIMULATED:
            return f"Flight mode change failed: {name} is not simulated"
        if name in NEEDS_POSITION and not self.has_position(now):
            return f"Flight mode change failed: {name} requires position"
        return None

    def arm_refusal(self, now: float) -> str | None:
        if self.mode not in ARMABLE:
            return "Arm: Mode not armable"
        if self.mode in NEEDS_POSITION and not self.has_position(now):
            return "PreArm: Need Position Estimate"
        return None

    def enter_mode(self, name: str, now: float) -> None:
        self._guided_reset()

    def _guided_reset(self) -> None:
        """ArduPilot's mode_guided.init(): no target, hold where it is."""
        self.guided, self.target, self.target_time = "hold", {}, -math.inf
        self.reset_loops()

    def auto_disarm_delay(self) -> float:
        return 0.0 if self.mode == "LAND" else float(self.param("DISARM_DELAY"))

    # -- commands ----------------------------------------------------------------------------------

    def takeoff(self, p: list[float], now: float) -> int:
        altitude = p[6]
        if (self.mode != "GUIDED" or not self.armed or not self.landed or not finite(altitude)
                or altitude <= 0.0):
            self.statustext("Takeoff failed", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_FAILED
        self.reset_loops()
        self.guided, self.target, self.target_time = "takeoff", {"z": float(self.home[2] + altitude)}, now
        return mavlink.MAV_RESULT_ACCEPTED

    def land(self, now: float) -> int:
        ok, _ = self.set_mode("LAND", now)
        return mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED

    def _on_request_data_stream(self, msg, now: float) -> None:
        """The older stream request MAVSDK and ground stations still send: a whole group at one rate."""
        groups = DATA_STREAMS if msg.req_stream_id == mavlink.MAV_DATA_STREAM_ALL else \
            {msg.req_stream_id: DATA_STREAMS.get(msg.req_stream_id, ())}
        interval_us = 1e6 / msg.req_message_rate if msg.start_stop and msg.req_message_rate > 0 else -1.0
        for msgids in groups.values():
            for msgid in msgids:
                self._set_interval(float(msgid), interval_us, now)

    # -- setpoints ---------------------------------------------------------------------------------

    def setpoint_received(self, msg, now: float) -> None:
        if self.mode not in ("GUIDED", "GUIDED_NOGPS"):
            return  # ArduPilot acts on guided targets only in its guided modes
        if msg.get_type() == "SET_ATTITUDE_TARGET":
            self._attitude_target(msg, now)
        elif self.mode == "GUIDED":
            self._position_target(msg, now)

    def _attitude_target(self, msg, now: float) -> None:
        mask = msg.type_mask
        rates_used = [not mask & bit for bit in (1, 2, 4)]
        q = [float(c) for c in msg.q]
        if (mask & 64 or (not mask & 128 and abs(math.sqrt(sum(c * c for c in q)) - 1.0) > 1e-3)
                or (any(rates_used) and not all(rates_used)) or not finite(*q, msg.thrust)):
            # Thrust ignored, a quaternion that is not a rotation, or only some body rates: ArduPilot
            # cannot fly it and resets guided control (measured).
            self.guided_resets += 1
            self._guided_reset()
            return
        target = {"thrust": float(msg.thrust)}
        if not mask & 128:
            target["roll"], target["pitch"], target["yaw"] = euler_from_quaternion(q)
        elif self.guided == "angle" and "pitch" in self.target:
            target["roll"], target["pitch"] = self.target["roll"], self.target["pitch"]
        else:
            target["roll"], target["pitch"], _ = self._euler()
        if all(rates_used):
            target["rates"] = (float(msg.body_roll_rate), float(msg.body_pitch_rate), float(msg.body_yaw_rate))
        self.guided, self.target, self.target_time = "angle", target, now

    def _position_target(self, msg, now: float) -> None:
        pos, vel, acc, yaw, yaw_rate = self.setpoint_world(msg)
        has = [not np.isnan(a).any() for a in (pos, vel, acc)]
        if msg.type_mask & 512:
            has = [False, False, False]  # "force" setpoints: not supported, ArduPilot stops
        if has[0]:
            kind = "position"
        elif has[1]:
            kind = "velocity"
        elif has[2]:
            kind = "accel"
        else:
            self.guided_resets += 1
            self._guided_reset()
            return
        if kind == "accel" and self.guided != "accel":
            self.target = {"v": self.state.velocity.copy()}  # accelerations integrate into a velocity
        target = {"p": pos, "v": vel if has[1] else self.target.get("v", self.state.velocity.copy()), "a": acc,
                  "yaw": yaw, "yaw_rate": yaw_rate}
        self.guided, self.target, self.target_time = kind, target, now

    # -- flying ------------------------------------------------------------------------------------

    def _lean_limit(self) -> float:
        return math.radians(self.param("ANGLE_MAX") / 100.0)

    def _speeds(self) -> tuple[float, float, float]:
        """Horizontal, up and down speed limits in m/s."""
        return (self.param("WPNAV_SPEED") / 100.0, self.param("WPNAV_SPEED_UP") / 100.0,
                self.param("WPNAV_SPEED_DN") / 100.0)

    def control(self, now: float, dt: float) -> np.ndarray:
        self.velocity_loop.a_max = self.param("WPNAV_ACCEL") / 100.0
        lean = self._lean_limit()
        _, up, down = self._speeds()
        if self.mode in ("GUIDED", "GUIDED_NOGPS") and self.guided == "angle":
            return self._fly_angle(now, dt, lean)
        if self.mode == "GUIDED":
            return self._fly_guided(now, dt, lean)
        if self.mode in ("LOITER", "POSHOLD", "BRAKE"):
            return self.command_velocity(self.hold_velocity(), dt, self.climb_to(self.hold_z, up, down), 0.0, lean)
        if self.mode == "LAND":
            v = self.hold_velocity() if self.has_position(now) else np.zeros(2)
            return self.command_velocity(v, dt, -self.param("LAND_SPEED") / 100.0, 0.0, lean)
        # STABILIZE, ALT_HOLD, GUIDED_NOGPS without a target: level, hold the height it had.
        return np.array([0.0, 0.0, self.climb_to(self.hold_z, up, down) if self.flew else 0.0, 0.0])

    def _fly_angle(self, now: float, dt: float, lean: float) -> np.ndarray:
        t = self.target
        if now - self.target_time > self.param("GUID_TIMEOUT"):
            return np.zeros(4)  # timed out: level, zero climb rate (holds altitude), no yaw rate
        if "rates" in t:
            roll_rate, pitch_rate, yaw_rate = t["rates"]
            if "yaw" not in t:  # rates only: the attitude integrates them
                t["roll"], t["pitch"] = t["roll"] + roll_rate * dt, t["pitch"] + pitch_rate * dt
                t["pitch"], t["roll"] = limit_lean(t["pitch"], t["roll"], lean)
            wz = -yaw_rate
        else:
            wz = self.yaw_rate_to(ned_yaw(t["yaw"]), self.drone_params.wz_max)
        _, up, down = self._speeds()
        thrust = min(max(t["thrust"], 0.0), 1.0)
        if int(self.param("GUID_OPTIONS")) & THRUST_IS_THRUST:
            hover = self.param("MOT_THST_HOVER")
            vz = THRUST_CLIMB_GAIN * (thrust * math.cos(math.hypot(t["pitch"], t["roll"])) / hover - 1.0)
        elif thrust >= 0.5:
            vz = (thrust - 0.5) * 2.0 * up
        else:
            vz = (thrust - 0.5) * 2.0 * down
        return self.command_tilt(t["pitch"], t["roll"], vz, wz, lean)

    def _fly_guided(self, now: float, dt: float, lean: float) -> np.ndarray:
        s, t = self.state, self.target
        speed, up, down = self._speeds()
        if self.guided == "takeoff":
            if s.position[2] >= t["z"] - TAKEOFF_REACHED:
                self.guided, self.hold_z, self.hold_xy = "hold", t["z"], s.position[:2].copy()
            else:
                return self.command_velocity(self.hold_velocity(), dt, self.take_off_to(t["z"], up), 0.0, lean)
        if self.landed:
            return np.zeros(4)  # guided targets do not lift it off the floor: that takes a takeoff
        timed_out = self.guided in ("velocity", "accel") and now - self.target_time > self.param("GUID_TIMEOUT")
        if self.guided == "hold" or timed_out:
            if timed_out:  # stop, then hold where it stopped
                self._guided_reset()
            return self.command_velocity(self.hold_velocity(), dt, self.climb_to(self.hold_z, up, down), 0.0, lean)
        if self.guided == "position":
            v = POSITION_P * (t["p"][:2] - s.position[:2])
            vz = self.climb_to(t["p"][2], up, down)
        else:
            if self.guided == "accel":
                t["v"] = t["v"] + np.nan_to_num(t["a"]) * dt
            v, vz = t["v"][:2], float(np.clip(t["v"][2], -down, up))
        norm = float(np.linalg.norm(v))
        v = v * (speed / norm) if norm > speed else v
        self.hold_z = float(s.position[2])
        if not math.isnan(t["yaw_rate"]):
            wz = t["yaw_rate"]
        elif not math.isnan(t["yaw"]):
            wz = self.yaw_rate_to(t["yaw"], self.drone_params.wz_max)
        elif norm > FACE_TRAVEL_SPEED:  # yaw ignored: face the direction of travel
            wz = self.yaw_rate_to(math.atan2(v[1], v[0]), self.drone_params.wz_max)
        else:
            wz = 0.0
        a = self.velocity_loop(v, s.velocity[:2], dt)
        if self.guided == "accel":
            a = a + np.nan_to_num(t["a"][:2])  # the commanded acceleration, the velocity loop correcting
        return self.command_accel(a, vz, wz, lean)

    def truth_extra(self) -> dict:
        return {**super().truth_extra(), "guided": self.guided, "guided_resets": self.guided_resets,
                "target_age": None if self.target_time == -math.inf else self.clock() - self.target_time}

