"""A simulated PX4 multicopter on MAVLink 2, behaving as real PX4 SIH did (docs/vehicles.md).

- Streams its default set (PX4's "normal" link rates) until told otherwise by SET_MESSAGE_INTERVAL.
- OFFBOARD is entered only while setpoints stream (for about a second, the last less than 0.5 s old);
  SET_POSITION_TARGET_LOCAL_NED positions, velocities, accelerations and yaw / yaw rate are tracked, and
  SET_ATTITUDE_TARGET thrust is raw normalised thrust (MPC_THR_HOVER hovers), not a climb rate.
- It boots in LOITER (Hold), as PX4 SIH does.
- When setpoints stop for COM_OF_LOSS_T it leaves OFFBOARD for the failsafe COM_OBL_RC_ACT names
  (position mode by default). Without an RC receiver (the default; `rc=True` gives it one) a mode that
  needs a pilot's sticks (position, altitude, manual) lands instead, as PX4 SIH did: it descended and
  touched down about 4 s after the setpoints stopped. Only 5 (Hold) holds where it is.
- After a landing that began in OFFBOARD (asked for, or a failsafe's) it reports OFFBOARD while
  disarmed and refuses to arm ("Resolve system health failures first") until the mode changes.
- MAV_CMD_NAV_TAKEOFF climbs to MIS_TAKEOFF_ALT in TAKEOFF, then LOITER (Hold); EXTENDED_SYS_STATE says
  TAKEOFF at once, while the mode shows in the next 1 Hz HEARTBEAT. MAV_CMD_NAV_LAND lands and disarms
  COM_DISARM_LAND after touching down.
- Its offboard velocity loop responds as PX4 SIH's did (`response="real"`, the default): softer than
  the nominal gains, on a lagged velocity estimate, so that a velocity setpoint v + a * tau (tau 0.5 s)
  gives about 0.43 of the acceleration a, while the same acceleration as feed-forward beside a velocity
  reference is flown at about 1.0; its yaw rate follows at 0.87 of the command with a 0.38 s lag.
  `response="ideal"` keeps a stiff loop that tracks velocity at once.
Mode names are pymavlink's (POSCTL, LOITER for AUTO.LOITER, TAKEOFF, LAND, OFFBOARD, ...).
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.mavutil import interpret_px4_mode, px4_map

from follower.sim.vehicles.guidance import POSITION_P, VelocityLoop, limit_lean
from follower.sim.vehicles.mavlink import AIRFRAME, MavlinkVehicle
from follower.sim.vehicles.parameters import param_int_bytewise, param_int_from_bytewise
from follower.sim.vehicles.telemetry import ORIGIN
from follower.sim.vehicles.wire import euler_from_quaternion, finite, mavlink, ned_yaw

NEEDS_POSITION = ("POSCTL", "LOITER", "TAKEOFF", "OFFBOARD")
SIMULATED = ("MANUAL", "STABILIZED", "ALTCTL", "POSCTL", "LOITER", "TAKEOFF", "LAND", "OFFBOARD")
ARMABLE = ("MANUAL", "STABILIZED", "ALTCTL", "POSCTL", "LOITER", "TAKEOFF", "OFFBOARD")
ALIASES = {"AUTO.LOITER": "LOITER", "HOLD": "LOITER", "AUTO.TAKEOFF": "TAKEOFF", "AUTO.LAND": "LAND",
           "POSITION": "POSCTL", "ALTITUDE": "ALTCTL", "STABILIZE": "STABILIZED"}
# COM_OBL_RC_ACT: what to do when offboard setpoints stop. Return is not simulated; PX4 falls back to
# landing where it cannot return, and so does this vehicle.
OFFBOARD_LOSS_ACTIONS = {0: "POSCTL", 1: "ALTCTL", 2: "STABILIZED", 3: "LAND", 4: "LAND", 5: "LOITER"}
NEEDS_STICKS = ("POSCTL", "ALTCTL", "STABILIZED", "MANUAL")  # without RC, a failsafe into these lands
# The offboard response measured on PX4 SIH (see the module's docstring): velocity loop gains, the lag of
# the velocity estimate it closes on, and the yaw rate's gain and lag.
REAL_VELOCITY_LOOP = {"kp": 0.9, "ki": 0.2, "kd": 0.2, "estimate_lag": 0.05}
REAL_YAW_RATE = (0.87, 0.38)
RESPONSES = ("real", "ideal")
OFFBOARD_WARMUP = 0.8  # s of uninterrupted setpoints before OFFBOARD is available ("about 1 s")
OFFBOARD_FRESH = 0.5  # s: the last setpoint must be younger than this to switch to OFFBOARD
STREAM_GAP = 0.5  # s between setpoints that ends a stream
THRUST_CLIMB_GAIN = 10.0  # m/s of climb per unit of thrust above hover: 0.6 climbs about 2 m/s
TAKEOFF_REACHED = 0.1  # m below the takeoff altitude counts as there

INT32, REAL32 = mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_REAL32

# PX4's default streams on a normal-mode link (Hz).
DEFAULT_STREAMS = {
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 15.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}


class SimPX4(MavlinkVehicle):
    AUTOPILOT = mavlink.MAV_AUTOPILOT_PX4
    NAME = "px4"
    START_MODE = "LOITER"
    FIRMWARE = (1, 16, 0)
    CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
    ARM_REFUSED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    DISARM_REFUSED = mavlink.MAV_RESULT_DENIED
    MODE_REFUSED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    UNKNOWN_STREAM_RESULT = mavlink.MAV_RESULT_FAILED
    UNKNOWN_MESSAGE_RESULT = mavlink.MAV_RESULT_DENIED
    SET_MODE_ACK_COMMAND = mavlink.MAV_CMD_DO_SET_MODE  # PX4 turns SET_MODE into the command and acks that
    DEFAULT_STREAMS = DEFAULT_STREAMS
    # Real defaults (PX4 main), in PX4's units.
    PARAMS = {
        "COM_OF_LOSS_T": (1.0, REAL32),  # s without setpoints before offboard is lost
        "COM_OBL_RC_ACT": (0, INT32),  # offboard loss action (see OFFBOARD_LOSS_ACTIONS)
        "COM_DISARM_LAND": (2.0, REAL32),  # s on the floor after landing before disarming
        "COM_DISARM_PRFLT": (10.0, REAL32),  # s armed on the floor without taking off before disarming
        "MIS_TAKEOFF_ALT": (2.5, REAL32),  # m
        "MPC_XY_VEL_MAX": (12.0, REAL32),  # m/s
        "MPC_Z_VEL_MAX_UP": (3.0, REAL32),  # m/s
        "MPC_Z_VEL_MAX_DN": (1.5, REAL32),  # m/s
        "MPC_ACC_HOR": (3.0, REAL32),  # m/s^2
        "MPC_TILTMAX_AIR": (45.0, REAL32),  # deg
        "MPC_THR_HOVER": (0.5, REAL32),
        "MPC_TKO_SPEED": (1.5, REAL32),  # m/s
        "MPC_LAND_SPEED": (0.7, REAL32),  # m/s
        "MPC_YAWRAUTO_MAX": (45.0, REAL32),  # deg/s
        "SYS_HITL": (0, INT32),
    }

    drone_params = AIRFRAME

    def __init__(self, world, listen: str, *, rc: bool = False, response: str = "real", **options):
        if response not in RESPONSES:
            raise ValueError(f"response must be one of {', '.join(RESPONSES)}, not {response!r}")
        self.rc = bool(rc)  # an RC receiver with a pilot behind it
        self.response = response
        self.yaw_rate = 0.0  # the yaw rate offboard flies (lagged in the real response)
        self.land_from: str | None = None  # the mode a landing under way began in
        self.stream_start: float | None = None  # first setpoint of the current uninterrupted stream
        self.last_setpoint: float | None = None
        self.offboard: dict = {}  # the setpoint OFFBOARD flies, in the world frame
        self.failsafe: str | None = None  # why the vehicle is in a failsafe mode
        self.landed_in_offboard = False
        self.takeoff_z = 0.0
        super().__init__(world, listen, **options)
        if response == "real":
            self.velocity_loop = VelocityLoop(**REAL_VELOCITY_LOOP)
        self.handlers["PING"] = self._on_ping

    # -- modes -------------------------------------------------------------------------------------

    def custom_mode(self) -> int:
        _, main, sub = px4_map[self.mode]
        return (main << 16) | (sub << 24)

    def base_mode(self) -> int:
        flags = px4_map[self.mode][0]
        return flags | mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else flags

    def mode_from_command(self, custom: float, sub: float) -> str | None:
        main, sub = int(custom), int(sub) if int(custom) == 4 else 0
        return self.mode_from_custom((main << 16) | (sub << 24))

    def mode_from_custom(self, custom_mode: int) -> str | None:
        name = interpret_px4_mode(0, custom_mode)
        return name if name in px4_map else None

    def mode_alias(self, name: str) -> str | None:
        name = ALIASES.get(name, name)
        return name if name in px4_map else None

    def offboard_available(self, now: float) -> bool:
        return (self.last_setpoint is not None and now - self.last_setpoint < OFFBOARD_FRESH
                and now - self.stream_start >= OFFBOARD_WARMUP)

    def mode_refusal(self, name: str, now: float) -> str | None:
        if name not in SIMULATED:
            return f"Switching to {name} is not simulated"
        if name in NEEDS_POSITION and not self.has_position(now):
            return f"Switching to {name} is currently not available: no position"
        if name == "OFFBOARD" and name != self.mode and not self.offboard_available(now):
            return "Switching to Offboard is currently not available"
        return None

    def arm_refusal(self, now: float) -> str | None:
        if self.mode not in ARMABLE:
            return f"Arming denied: not possible in {self.mode}"
        if self.mode in NEEDS_POSITION and not self.has_position(now):
            return "Arming denied: no position estimate"
        if self.mode == "OFFBOARD" and self.landed_in_offboard:
            return "Arming denied: Resolve system health failures first"
        if self.mode == "OFFBOARD" and not self.offboard_available(now):
            return "Arming denied: offboard not ready, switch modes first"
        return None

    def enter_mode(self, name: str, now: float) -> None:
        if name != "LAND":
            self.land_from = None
        self.reset_loops()
        self.yaw_rate = 0.0
        self.landed_in_offboard = False
        self.failsafe = None
        if name == "TAKEOFF":
            home_z = self.home[2] if self.home is not None else float(self.state.position[2])
            self.takeoff_z = home_z + self.param("MIS_TAKEOFF_ALT")

    def in_failsafe(self) -> bool:
        return self.failsafe is not None

    def auto_disarm_delay(self) -> float:
        return self.param("COM_DISARM_LAND") if self.flew else self.param("COM_DISARM_PRFLT")

    def disarm(self, now: float, force: bool = False, reason: str = "") -> int:
        land_from = self.land_from
        result = super().disarm(now, force, reason)
        if not self.armed and self.flew and "OFFBOARD" in (self.mode, land_from):
            # Landed, PX4 falls back to the mode its operator last chose: OFFBOARD, now unusable.
            self.mode, self.land_from, self.landed_in_offboard = "OFFBOARD", None, True
        return result

    def _landed_state(self) -> int:
        if self.armed and self.mode == "TAKEOFF" and not self.flew_high_enough():
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        return super()._landed_state()

    def flew_high_enough(self) -> bool:
        return float(self.state.position[2]) >= self.takeoff_z - TAKEOFF_REACHED

    def _sys_status(self, now: float):
        msg = super()._sys_status(now)
        if self.rc:
            rc = mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
            msg.onboard_control_sensors_present |= rc
            msg.onboard_control_sensors_enabled |= rc
            msg.onboard_control_sensors_health |= rc
        return msg

    # -- parameters: PX4 sends integers bytewise -----------------------------------------------------

    def param_to_wire(self, p) -> float:
        return param_int_bytewise(p.value) if p.type == INT32 else p.value

    def param_from_wire(self, value: float, kind: int) -> float:
        return param_int_from_bytewise(value) if kind == INT32 else value

    # -- commands ----------------------------------------------------------------------------------

    def takeoff(self, p: list[float], now: float) -> int:
        ok, _ = self.set_mode("TAKEOFF", now)
        if not ok:
            self.statustext("Takeoff denied! Please disarm and retry", mavlink.MAV_SEVERITY_CRITICAL)
            return mavlink.MAV_RESULT_FAILED
        if finite(p[6]):  # an altitude AMSL; NaN (what MAVSDK sends) means MIS_TAKEOFF_ALT
            self.takeoff_z = p[6] - ORIGIN[2]
        return mavlink.MAV_RESULT_ACCEPTED

    def land(self, now: float) -> int:
        before = self.mode
        ok, _ = self.set_mode("LAND", now)
        if ok and before != "LAND":
            self.land_from = before
        return mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED

    def _on_ping(self, msg, now: float) -> None:
        """PX4 answers a PING request (target 0) with the same time and sequence, addressed back."""
        if msg.target_system == 0:
            self._outbox.append(self.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                     msg.get_srcComponent()))

    # -- setpoints ---------------------------------------------------------------------------------

    def setpoint_received(self, msg, now: float) -> None:
        """Every setpoint keeps the offboard signal alive, in any mode; OFFBOARD flies the latest."""
        if msg.get_type() == "SET_ATTITUDE_TARGET":
            setpoint = self._attitude_setpoint(msg)
        else:
            setpoint = self._position_setpoint(msg)
        if setpoint is None:
            self.rejected += 1
            return
        if self.last_setpoint is None or now - self.last_setpoint > STREAM_GAP:
            self.stream_start = now
        self.last_setpoint = now
        self.offboard = setpoint

    def _position_setpoint(self, msg) -> dict | None:
        pos, vel, acc, yaw, yaw_rate = self.setpoint_world(msg)
        if np.isnan(np.concatenate([pos, vel, acc])).all():
            return None
        return {"kind": "local", "p": pos, "v": vel, "a": acc, "yaw": yaw, "yaw_rate": yaw_rate}

    def _attitude_setpoint(self, msg) -> dict | None:
        mask = msg.type_mask
        q = [float(c) for c in msg.q]
        if mask & 64 or not finite(*q, msg.thrust):
            return None
        setpoint = {"kind": "attitude", "thrust": float(msg.thrust)}
        if not mask & 128:
            setpoint["roll"], setpoint["pitch"], setpoint["yaw"] = euler_from_quaternion(q)
        else:
            setpoint["rates"] = tuple(float(r) if not mask & bit else 0.0 for r, bit in
                                      ((msg.body_roll_rate, 1), (msg.body_pitch_rate, 2), (msg.body_yaw_rate, 4)))
            if "rates" in self.offboard:  # a stream of rates keeps integrating the same attitude
                setpoint["attitude"] = self.offboard.get("attitude")
        return setpoint

    # -- flying ------------------------------------------------------------------------------------

    def _limits(self) -> tuple[float, float, float, float]:
        """Lean (rad), horizontal, up and down speed (m/s)."""
        return (math.radians(self.param("MPC_TILTMAX_AIR")), self.param("MPC_XY_VEL_MAX"),
                self.param("MPC_Z_VEL_MAX_UP"), self.param("MPC_Z_VEL_MAX_DN"))

    def update(self, now: float) -> None:
        if (self.mode == "OFFBOARD" and self.armed and self.last_setpoint is not None
                and now - self.last_setpoint > self.param("COM_OF_LOSS_T")):
            self._offboard_lost(now)
        super().update(now)

    def _offboard_lost(self, now: float) -> None:
        action = int(self.param("COM_OBL_RC_ACT"))
        if action in (6, 7):  # terminate / disarm
            self.failsafe = "offboard lost"
            self.disarm(now, force=True, reason="Failsafe: offboard lost, disarming")
            return
        target = OFFBOARD_LOSS_ACTIONS.get(action, "POSCTL")
        if target in NEEDS_POSITION and not self.has_position(now):
            target = "ALTCTL"
        if target in NEEDS_STICKS and not self.rc:
            self.statustext(f"Failsafe activated: offboard lost, {target} without RC: landing",
                            mavlink.MAV_SEVERITY_CRITICAL)
            target = "LAND"
        else:
            self.statustext(f"Failsafe activated: offboard lost, switching to {target}", mavlink.MAV_SEVERITY_CRITICAL)
        self.mode = target
        self.enter_mode(target, now)
        if target == "LAND":
            self.land_from = "OFFBOARD"
        self.failsafe = "offboard lost"

    def control(self, now: float, dt: float) -> np.ndarray:
        lean, speed, up, down = self._limits()
        self.velocity_loop.a_max = self.param("MPC_ACC_HOR")
        s = self.state
        if self.mode == "OFFBOARD":
            return self._fly_offboard(dt, lean, speed, up, down)
        if self.mode == "TAKEOFF":
            if s.position[2] >= self.takeoff_z - TAKEOFF_REACHED:
                self.mode = "LOITER"
                self.enter_mode("LOITER", now)
            else:
                vz = self.take_off_to(self.takeoff_z, self.param("MPC_TKO_SPEED"))
                return self.command_velocity(self.hold_velocity(), dt, vz, 0.0, lean)
        if self.mode in ("POSCTL", "LOITER"):
            return self.command_velocity(self.hold_velocity(), dt, self.climb_to(self.hold_z, up, down), 0.0, lean)
        if self.mode == "LAND":
            return self.command_velocity(self.hold_velocity(), dt, -self.param("MPC_LAND_SPEED"), 0.0, lean)
        # MANUAL, STABILIZED, ALTCTL with the sticks centred: level, hold the height it had.
        return np.array([0.0, 0.0, self.climb_to(self.hold_z, up, down) if self.flew else 0.0, 0.0])

    def _fly_offboard(self, dt: float, lean: float, speed: float, up: float, down: float) -> np.ndarray:
        sp, s = self.offboard, self.state
        if not sp:  # OFFBOARD is entered only with a setpoint; without one, hold
            return self.command_velocity(self.hold_velocity(), dt, self.climb_to(self.hold_z, up, down), 0.0, lean)
        yaw_limit = math.radians(self.param("MPC_YAWRAUTO_MAX"))
        if sp.get("kind") == "attitude":
            if "rates" in sp:  # body rates: the attitude target integrates them from where it is
                roll_rate, pitch_rate, yaw_rate = sp["rates"]
                roll, pitch, _ = sp.get("attitude") or self._euler()
                pitch, roll = limit_lean(pitch + pitch_rate * dt, roll + roll_rate * dt, lean)
                sp["attitude"] = (roll, pitch, 0.0)
                wz = -yaw_rate
            else:
                pitch, roll = limit_lean(sp["pitch"], sp["roll"], lean)
                wz = self.yaw_rate_to(ned_yaw(sp["yaw"]), self.drone_params.wz_max)
            lift = sp["thrust"] * math.cos(math.hypot(pitch, roll)) / self.param("MPC_THR_HOVER")
            vz = THRUST_CLIMB_GAIN * (lift - 1.0)
            return self.command_tilt(pitch, roll, float(np.clip(vz, -down, up)), wz, lean)
        p, v, a = sp["p"], sp["v"], sp["a"]
        # Horizontal: position, else velocity, else acceleration, else hold; the same for the vertical.
        if not np.isnan(p[:2]).any():
            v_xy = POSITION_P * (p[:2] - s.position[:2]) + np.nan_to_num(v[:2])
        elif not np.isnan(v[:2]).any():
            v_xy = v[:2]
        elif not np.isnan(a[:2]).any():
            v_xy = None
        else:
            v_xy = self.hold_velocity()
        if v_xy is not None:
            norm = float(np.linalg.norm(v_xy))
            v_xy = v_xy * (speed / norm) if norm > speed else v_xy
            a_xy = self.velocity_loop(v_xy, s.velocity[:2], dt) + np.nan_to_num(a[:2])
        else:
            a_xy = a[:2]
        if not math.isnan(p[2]):
            vz = self.climb_to(p[2], up, down) + (0.0 if math.isnan(v[2]) else float(v[2]))
        elif not math.isnan(v[2]):
            vz = float(v[2])
        elif not math.isnan(a[2]):
            vz = float(s.velocity[2] + a[2] * dt)
        else:
            vz = self.climb_to(self.hold_z, up, down)
        if not math.isnan(sp["yaw_rate"]):
            wz = sp["yaw_rate"]
            if self.response == "real":
                gain, lag = REAL_YAW_RATE
                self.yaw_rate += (gain * wz - self.yaw_rate) * min(1.0, dt / lag)
                wz = self.yaw_rate
        elif not math.isnan(sp["yaw"]):
            wz = self.yaw_rate_to(sp["yaw"], yaw_limit)
        else:
            wz = 0.0
        return self.command_accel(a_xy, float(np.clip(vz, -down, up)), wz, lean)

    def truth_extra(self) -> dict:
        return {**super().truth_extra(), "failsafe": self.failsafe,
                "offboard_available": self.offboard_available(self.clock()),
                "landed_in_offboard": self.landed_in_offboard, "rc": self.rc, "response": self.response}
