"""Typed values and the conventions every part of the program relies on.

Frame: the drone's yaw-only ("stabilised") body frame, REP-103: x forward, y left, z up.
SI units everywhere: metres, seconds, radians. Vehicle units exist only inside link adapters.

The array forms are the canonical ones (the dataset, the models and the controller use them):

- pose      shape (..., 4) = (x, y, z, theta): the head relative to the drone, in the drone's
            yaw frame; theta = wrap(yaw_head - yaw_drone - pi), 0 when the user faces the drone.
- velocity  shape (..., 2) = (vx, vy): the drone's horizontal velocity in its yaw frame.
- control   shape (..., 4) = (ax, ay, vz, wz): horizontal accelerations (m/s^2), climb rate
            (m/s), yaw rate (rad/s, positive counter-clockwise, seen from above).

The typed forms carry their units in their field names where a mistake would fly: a vehicle link's
send() takes a `Control(ax_mps2, ay_mps2, vz_mps, wz_radps)`, which refuses a NaN, an infinity or a
value in other units when it is built.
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


# Control's fields: (name, unit as written in messages). The array form's order is CONTROL_FIELDS.
CONTROL_UNITS = (("ax_mps2", "m/s^2"), ("ay_mps2", "m/s^2"), ("vz_mps", "m/s"), ("wz_radps", "rad/s"))
_FLOAT_MAX = 1.7976931348623157e308


@dataclass(frozen=True, slots=True)
class Control:
    """A command in SI units, its unit in each field's name (see the module docstring): what a link's
    send() takes. Refused at construction unless every field is a finite real number (a NaN, an
    infinity, a bool, a string or a quantity that carries units of its own raise, naming the field)."""

    ax_mps2: float  # forward acceleration, m/s^2, yaw frame
    ay_mps2: float  # leftward acceleration, m/s^2
    vz_mps: float  # climb rate, m/s, positive up
    wz_radps: float  # yaw rate, rad/s, positive counter-clockwise seen from above

    def __post_init__(self):
        for name, unit in CONTROL_UNITS:
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
                carried = getattr(value, "units", getattr(value, "unit", None))
                what = f"a quantity in {carried}" if carried is not None else type(value).__name__
                raise TypeError(f"Control.{name} must be a plain number in {unit}, not {what} ({value!r})")
            number = float(value) if abs(value) <= _FLOAT_MAX else math.inf  # an int too large for a float
            if not math.isfinite(number):
                raise ValueError(f"Control.{name} must be finite (in {unit}), not {value!r}")
            object.__setattr__(self, name, number)

    def as_array(self) -> np.ndarray:
        return np.array([self.ax_mps2, self.ay_mps2, self.vz_mps, self.wz_radps], dtype=np.float64)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        """np.asarray(control): the array form, for code that still takes one."""
        return self.as_array() if dtype is None else self.as_array().astype(dtype)

    @classmethod
    def from_array(cls, a) -> "Control":
        """From the array form (ax, ay, vz, wz) in m/s^2, m/s^2, m/s, rad/s; ValueError for another
        shape or a value that is not finite."""
        values = np.asarray(a, dtype=np.float64)
        if values.shape != (4,):
            raise ValueError(f"a control is (ax, ay, vz, wz) in m/s^2, m/s^2, m/s, rad/s: 4 numbers, "
                             f"not an array of shape {values.shape}")
        return cls(*(float(v) for v in values))

    def as_dict(self) -> dict[str, float]:
        return {name: getattr(self, name) for name, _ in CONTROL_UNITS}

    @classmethod
    def from_dict(cls, fields: dict) -> "Control":
        """From {"ax_mps2": ..., "ay_mps2": ..., "vz_mps": ..., "wz_radps": ...}. A key in other units
        (wz_dps, vz_cmps, ...) or without any (ax) is refused, naming the field it should have been."""
        names = [name for name, _ in CONTROL_UNITS]
        quantity = {name.split("_")[0]: name for name in names}  # "wz" -> "wz_radps"
        wrong = [f"{key!r} (convert it to {quantity[str(key).split('_')[0]]})" if str(key).split("_")[0] in quantity
                 else repr(key) for key in fields if key not in names]
        missing = [name for name in names if name not in fields]
        if wrong or missing:
            raise ValueError("a control's fields are " + ", ".join(names) + (
                f"; not {', '.join(wrong)}" if wrong else "") + (f"; missing {', '.join(missing)}" if missing else ""))
        return cls(**{name: fields[name] for name in names})

    @classmethod
    def hover(cls) -> "Control":
        """Zero tilt, zero climb, zero yaw rate."""
        return cls(0.0, 0.0, 0.0, 0.0)

    @property
    def is_hover(self) -> bool:
        return self.ax_mps2 == 0.0 and self.ay_mps2 == 0.0 and self.vz_mps == 0.0 and self.wz_radps == 0.0


HOVER = Control.hover()
