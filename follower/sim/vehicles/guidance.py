"""The loops a simulated autopilot closes around the world's drone, shared by ArduPilot and PX4: a
velocity loop, holding a position once braked, climbing, yawing to a heading, and turning an
acceleration or a tilt into the world's autopilot-level target (ax, ay, vz, wz in the yaw frame).

`Guidance` is a part of follower.sim.vehicles.mavlink.MavlinkVehicle: it reads the drone's state
(`self.state`) and owns the loops' state (`velocity_loop`, `hold_xy`, `hold_z`), which the autopilots'
modes set and reset.
"""

from __future__ import annotations

import math

import numpy as np

from follower.core.motion import GRAVITY as G
from follower.core.types import wrap_angle, world_to_yaw, yaw_to_world
from follower.sim.vehicles.wire import mavlink, ned_to_world, ned_yaw

POSITION_P = 1.0  # 1/s: position error -> velocity setpoint
YAW_P = 3.0  # 1/s: yaw error -> yaw rate
TAKEOFF_P = 2.0  # 1/s: height error -> climb rate at the end of a takeoff
BRAKED_SPEED = 0.2  # m/s: a holding mode latches its position once this slow
SETPOINT_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED,
                   mavlink.MAV_FRAME_BODY_OFFSET_NED)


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


class Guidance:
    """The shared loops (see the module docstring); the autopilots' control() calls them."""

    def _init_guidance(self) -> None:
        self.velocity_loop = VelocityLoop()
        self.reset_loops()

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
