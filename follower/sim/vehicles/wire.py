"""The MAVLink the simulated ArduPilot and PX4 speak: pymavlink's generated ardupilotmega dialect
(MAVLink 2), the vehicle's ids, and the frames and units of the wire.

Frames: MAVLink speaks NED with an FRD body. The world (follower.sim) is ENU-like, so, as REP-103 and
MAVROS map them, north = world y, east = world x, down = -z, and NED yaw = pi/2 - world yaw.
"""

from __future__ import annotations

import math
import os

import numpy as np

os.environ["MAVLINK20"] = "1"
os.environ["MAVLINK_DIALECT"] = "ardupilotmega"
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from follower.core.types import wrap_angle  # noqa: E402

SYSTEM_ID = 1
COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1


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


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)
