"""Typed values and the conventions every part of the program relies on.

Frame: the drone's yaw-only ("stabilised") body frame, REP-103: x forward, y left, z up.
SI units everywhere: metres, seconds, radians. Vehicle units exist only inside link adapters.

The array forms are the canonical ones (the dataset, the models and the controller use them):

- pose      shape (..., 4) = (x, y, z, theta): the head relative to the drone, in the drone's
            yaw frame; theta = wrap(yaw_head - yaw_drone - pi), 0 when the user faces the drone.
- velocity  shape (..., 2) = (vx, vy): the drone's horizontal velocity in its yaw frame.
- control   shape (..., 4) = (ax, ay, vz, wz): horizontal accelerations (m/s^2), climb rate
            (m/s), yaw rate (rad/s, positive counter-clockwise, seen from above).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

POSE_FIELDS = ("x", "y", "z", "theta")
VELOCITY_FIELDS = ("vx", "vy")
CONTROL_FIELDS = ("ax", "ay", "vz", "wz")

# Shape of every image that reaches a policy: rows, columns, RGB.
IMAGE_SHAPE = (60, 108, 3)


def wrap_angle(angle):
    """Wrap an angle (scalar or array) into [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def world_to_yaw(v_xy, yaw):
    """Rotate horizontal world-frame vectors (..., 2) into the yaw frame of a drone with world yaw `yaw`.
    Extra trailing components (e.g. z of a 3-vector) pass through unchanged."""
    return _rotate(v_xy, -np.asarray(yaw, dtype=np.float64))


def yaw_to_world(v_xy, yaw):
    """Rotate yaw-frame vectors (..., 2) into the world frame (the inverse of world_to_yaw)."""
    return _rotate(v_xy, np.asarray(yaw, dtype=np.float64))


def _rotate(v, angle):
    v = np.asarray(v, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    out = v.copy()
    out[..., 0] = c * v[..., 0] - s * v[..., 1]
    out[..., 1] = s * v[..., 0] + c * v[..., 1]
    return out


def _finite(values: tuple[float, ...]) -> bool:
    return all(math.isfinite(v) for v in values)


@dataclass(frozen=True, slots=True)
class Pose:
    """Head pose relative to the drone (see module docstring)."""

    x: float
    y: float
    z: float
    theta: float

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z, self.theta], dtype=np.float64)

    @classmethod
    def from_array(cls, a) -> "Pose":
        x, y, z, theta = (float(v) for v in np.asarray(a, dtype=np.float64).reshape(4))
        return cls(x, y, z, theta)

    @property
    def is_finite(self) -> bool:
        return _finite((self.x, self.y, self.z, self.theta))

    @property
    def distance(self) -> float:
        """Horizontal distance from the drone to the head."""
        return math.hypot(self.x, self.y)


@dataclass(frozen=True, slots=True)
class Odometry:
    """What the vehicle reports about itself.

    vx, vy are in the yaw frame and are the only odometry a policy sees. The world-frame
    fields feed the safety fence and the flight log; any of them may be unknown (None), and
    the fence hovers when it needs a position it does not have.
    """

    vx: float
    vy: float
    yaw: float | None = None  # world yaw, rad
    position: tuple[float, float, float] | None = None  # world x, y, z, m
    velocity_world: tuple[float, float, float] | None = None  # world vx, vy, vz, m/s

    def velocity(self) -> np.ndarray:
        return np.array([self.vx, self.vy], dtype=np.float64)

    @property
    def is_finite(self) -> bool:
        return _finite((self.vx, self.vy))


@dataclass(frozen=True, slots=True)
class Control:
    """A command in SI units (see module docstring)."""

    ax: float
    ay: float
    vz: float
    wz: float

    def as_array(self) -> np.ndarray:
        return np.array([self.ax, self.ay, self.vz, self.wz], dtype=np.float64)

    @classmethod
    def from_array(cls, a) -> "Control":
        ax, ay, vz, wz = (float(v) for v in np.asarray(a, dtype=np.float64).reshape(4))
        return cls(ax, ay, vz, wz)

    @classmethod
    def hover(cls) -> "Control":
        """Zero tilt, zero climb, zero yaw rate."""
        return cls(0.0, 0.0, 0.0, 0.0)

    @property
    def is_finite(self) -> bool:
        return _finite((self.ax, self.ay, self.vz, self.wz))

    @property
    def is_hover(self) -> bool:
        return self.ax == 0.0 and self.ay == 0.0 and self.vz == 0.0 and self.wz == 0.0


HOVER = Control.hover()
