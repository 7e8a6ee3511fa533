"""The one place where MAVLink's frames meet ours.

MAVLink: local world NED (x north, y east, z down), yaw clockwise from north; body FRD (x forward,
y right, z down). Ours (docs/conventions.md): world ENU-like, REP-103 (x east, y north, z up), yaw
counter-clockwise from east; yaw frame FLU (x forward, y left, z up). Both permutations are their own
inverse, so each direction uses the same function.
"""

from __future__ import annotations

import math

import numpy as np

from follower.core.motion import GRAVITY
from follower.core.types import Odometry, world_to_yaw, wrap_angle, yaw_to_world


def ned_to_enu(v) -> np.ndarray:
    """World (north, east, down) -> (east, north, up); also the inverse."""
    n, e, d = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([e, n, -d])


enu_to_ned = ned_to_enu


def yaw_ned_to_enu(yaw: float) -> float:
    """Clockwise from north -> counter-clockwise from east, in [-pi, pi); also the inverse."""
    return wrap(math.pi / 2.0 - yaw)


yaw_enu_to_ned = yaw_ned_to_enu


def frd_to_flu(v) -> np.ndarray:
    """Body forward-right-down -> forward-left-up (vectors and angular rates alike); also the inverse."""
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([x, -y, -z])


flu_to_frd = frd_to_flu


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> list[float]:
    """(w, x, y, z) of the aerospace Z-Y-X rotation (yaw, then pitch, then roll), NED/FRD, as
    SET_ATTITUDE_TARGET takes it."""
    cr, sr = math.cos(roll / 2.0), math.sin(roll / 2.0)
    cp, sp = math.cos(pitch / 2.0), math.sin(pitch / 2.0)
    cy, sy = math.cos(yaw / 2.0), math.sin(yaw / 2.0)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


def tilt_from_acceleration(ax: float, ay: float, max_tilt: float) -> tuple[float, float]:
    """(roll, pitch) in FRD, rad, that accelerate a level-flying multirotor by (ax, ay) of our yaw frame.

    A tilt gives g * tan(tilt) along its axis. Forward (+x) needs the nose down: negative pitch. Left
    (+y ours, -y FRD) needs the left side down: negative roll. Each angle is limited to +-max_tilt.
    """
    pitch = -math.atan(ax / GRAVITY)
    roll = -math.atan(ay / GRAVITY)
    return _clip(roll, max_tilt), _clip(pitch, max_tilt)


def odometry_from_ned(position_ned, velocity_ned, yaw_ned: float) -> Odometry:
    """Odometry in our frames from LOCAL_POSITION_NED and ATTITUDE's yaw."""
    position = ned_to_enu(position_ned)
    velocity = ned_to_enu(velocity_ned)
    yaw = yaw_ned_to_enu(yaw_ned)
    vx, vy = world_to_yaw(velocity[:2], yaw)
    return Odometry(
        vx=float(vx),
        vy=float(vy),
        yaw=yaw,
        position=tuple(float(v) for v in position),
        velocity_world=tuple(float(v) for v in velocity),
    )


def velocity_target_ned(velocity_enu, accel_yaw_frame, yaw_enu: float, tau: float, climb: float) -> np.ndarray:
    """The NED velocity setpoint (north, east, down) for a yaw-frame acceleration command: the velocity
    the command asks to reach within tau (v + a * tau, horizontally) and the commanded climb rate."""
    horizontal = np.asarray(velocity_enu, dtype=np.float64)[:2] + tau * yaw_to_world(accel_yaw_frame, yaw_enu)
    return enu_to_ned([horizontal[0], horizontal[1], climb])


def wrap(angle: float) -> float:
    """A scalar angle in [-pi, pi), as a float."""
    return float(wrap_angle(angle))


def _clip(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))
