"""The safety fence: a pure function that clamps every command before it reaches the vehicle.

The fence is an axis-aligned box in the world frame. For each horizontal wall b it bounds the
world-frame acceleration with the braking law of the authors' arena

    a(b) = ((b - x - v * delay) / eta - v) / tau

(the acceleration a velocity controller would command to stop at the wall), which is an upper bound
for the far wall and a lower bound for the near one, then limits each component to +-a_max.

That law alone does not keep a drone inside when its acceleration is limited: it lets the speed
grow with the distance to the wall and then asks for more braking than a_max allows (a double
integrator flown into a wall from rest overshot it by 0.29 m with the defaults; bench/fence_overshoot.py).
So each wall also gets a stopping-distance bound: the largest acceleration for which, after one
control period dt, braking at a_brake (< a_max) still stops before the wall. For a drone that
obeys its acceleration this makes the box invariant: from any state that can still stop, the fence
never commands one that cannot. The stopping bound wins where the two disagree. The
climb rate is bounded so that the drone approaches the ceiling and the floor exponentially,
vz <= (z_hi - z) / eta_z and vz >= (z_lo - z) / eta_z, and limited to +-vz_max. The yaw rate is
limited to +-wz_max (yawing cannot leave the box).

Outside the box by more than `margin` on any axis, or when the position, velocity or yaw is unknown
or non-finite, the result is hover: zero tilt, zero climb, zero yaw rate. A non-finite command also
gives hover. The braking law already pushes a drone that is between the box and the margin back in.

The acceleration components are clamped in the world frame, where the walls are, and rotated back
into the drone's yaw frame; the yaw frame's x axis points along the world yaw.
"""

from __future__ import annotations

import math

import numpy as np
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, Strict, model_validator

from follower.core.motion import CONTROL_PERIOD
from follower.core.types import HOVER, world_to_yaw, yaw_to_world

# Box walls in metres: a few hundred metres either way, the floor and ceiling within 0..150 m (about
# the legal ceiling of a small drone). Strict(False) on the pair only: TOML gives [lo, hi] as a list;
# the numbers themselves stay strict and finite.
_Horizontal = Annotated[float, Field(ge=-500.0, le=500.0)]
_Vertical = Annotated[float, Field(ge=0.0, le=150.0)]
Interval = Annotated[tuple[_Horizontal, _Horizontal], Strict(False)]
VerticalInterval = Annotated[tuple[_Vertical, _Vertical], Strict(False)]


class Fence(BaseModel):
    """Box and gains; the defaults are the authors' arena."""

    # strict: no numbers from strings or booleans; allow_inf_nan=False: `margin = inf` would switch off
    # the outside-the-box hover and `wz_max = inf` let any yaw rate through. Every bound is finite.
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    x: Interval = Field((-2.4, 2.4), description="box, world x (low, high)", json_schema_extra={"unit": "m"})
    y: Interval = Field((-2.4, 2.4), description="box, world y (low, high)", json_schema_extra={"unit": "m"})
    z: VerticalInterval = Field((0.5, 2.0), description="box, height (floor, ceiling)", json_schema_extra={"unit": "m"})
    margin: float = Field(0.5, ge=0.0, le=5.0, description="outside the box beyond which the fence hovers",
                          json_schema_extra={"unit": "m"})
    eta: float = Field(1.0, ge=0.05, le=10.0, description="time constant to reach a wall", json_schema_extra={"unit": "s"})
    tau: float = Field(0.5, ge=0.05, le=10.0, description="time constant of the braking velocity loop",
                       json_schema_extra={"unit": "s"})
    delay: float = Field(0.1, ge=0.0, le=2.0, description="latency the braking law anticipates", json_schema_extra={"unit": "s"})
    a_max: float = Field(1.0, ge=0.05, le=10.0, description="per-component horizontal limit", json_schema_extra={"unit": "m/s^2"})
    a_brake: float = Field(0.8, ge=0.05, le=10.0, description="braking the stopping bound counts on (<= a_max)",
                           json_schema_extra={"unit": "m/s^2"})
    dt: float = Field(CONTROL_PERIOD, ge=0.005, le=1.0, description="control period (one command is held this long)",
                      json_schema_extra={"unit": "s"})
    eta_z: float = Field(1.0, ge=0.05, le=10.0, description="time constant to reach ceiling or floor",
                         json_schema_extra={"unit": "s"})
    vz_max: float = Field(1.0, ge=0.01, le=5.0, description="climb and descent limit", json_schema_extra={"unit": "m/s"})
    wz_max: float = Field(2.0, ge=0.01, le=2.0 * math.pi, description="yaw-rate limit", json_schema_extra={"unit": "rad/s"})

    @model_validator(mode="after")
    def _ordered(self) -> "Fence":
        for name in ("x", "y", "z"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"fence.{name} must be a finite (low, high) with low < high, got {(lo, hi)}")
        if self.a_brake > self.a_max:
            raise ValueError(f"fence.a_brake ({self.a_brake}) must not exceed fence.a_max ({self.a_max})")
        return self



def _all_finite(*arrays) -> bool:
    return all(a is not None and np.all(np.isfinite(np.asarray(a, dtype=np.float64))) for a in arrays)


def outside_margin(position, fence: Fence) -> bool:
    """True when the position is farther than the margin outside the box on any axis."""
    for p, (lo, hi) in zip(position, (fence.x, fence.y, fence.z)):
        if p < lo - fence.margin or p > hi + fence.margin:
            return True
    return False


def hover_reason(u, position, velocity, yaw, fence: Fence) -> str | None:
    """Why clamp() answers hover whatever the command asks, None when it clamps the command: a
    non-finite command, an unknown or non-finite position, velocity or yaw, or outside the margin."""
    for value, what in ((u, "the command"), (position, "the position"), (velocity, "the velocity"), (yaw, "the yaw")):
        if not _all_finite(value):
            return f"{what} is {'unknown' if value is None else 'not finite'}"
    if outside_margin(np.asarray(position, dtype=np.float64).reshape(3), fence):
        return "outside the fence margin"
    return None


def braking_bounds(p: float, v: float, lo: float, hi: float, fence: Fence) -> tuple[float, float]:
    """(min, max) world acceleration along one axis from the braking law for both walls."""
    a_lo = ((lo - p - v * fence.delay) / fence.eta - v) / fence.tau
    a_hi = ((hi - p - v * fence.delay) / fence.eta - v) / fence.tau
    return a_lo, a_hi


def stopping_bound(gap: float, v: float, dt: float, a_brake: float) -> float:
    """Largest acceleration a, held for dt, after which braking at a_brake stops within `gap`.

    Along one axis, towards a wall `gap` metres ahead (negative: already past it), with velocity v
    towards it. After the step: v1 = v + a dt, travelled v dt + a dt^2 / 2; then the stopping
    distance is max(v1, 0)^2 / (2 a_brake). The total is increasing in a, so the bound is the root.
    """
    # Root while v1 <= 0 (the drone is moving away by the end of the step: no stopping distance).
    a = 2.0 * (gap - v * dt) / dt**2
    if v + a * dt <= 0.0:
        return a
    # Otherwise the root of (dt^2 / 2a_b) a^2 + (dt^2 / 2 + v dt / a_b) a + (v dt + v^2 / 2a_b - gap) = 0.
    qa = dt * dt / (2.0 * a_brake)
    qb = dt * dt / 2.0 + v * dt / a_brake
    qc = v * dt + v * v / (2.0 * a_brake) - gap
    return (-qb + math.sqrt(max(qb * qb - 4.0 * qa * qc, 0.0))) / (2.0 * qa)


def acceleration_bounds(p: float, v: float, lo: float, hi: float, fence: Fence) -> tuple[float, float]:
    """(min, max) world acceleration along one axis: braking law and stopping bound, both walls."""
    law_lo, law_hi = braking_bounds(p, v, lo, hi, fence)
    stop_hi = stopping_bound(hi - p, v, fence.dt, fence.a_brake)
    stop_lo = -stopping_bound(p - lo, -v, fence.dt, fence.a_brake)
    # The stopping bounds are the guarantee: where the braking law disagrees with them, they win.
    a_lo = min(max(law_lo, stop_lo), stop_hi)
    a_hi = max(min(law_hi, stop_hi), stop_lo)
    return a_lo, a_hi


def clamp(u, position, velocity, yaw, fence: Fence | None = None) -> np.ndarray:
    """Clamp a body-frame command (ax, ay, vz, wz) to the fence.

    position: world (x, y, z) in m, or None if unknown.
    velocity: world (vx, vy) or (vx, vy, vz) in m/s, or None if unknown.
    yaw: world yaw of the drone in rad, or None if unknown.
    Returns a new array (ax, ay, vz, wz) in the body (yaw) frame.
    """
    fence = fence or Fence()
    u = np.asarray(u, dtype=np.float64).reshape(4)
    if hover_reason(u, position, velocity, yaw, fence) is not None:
        return HOVER.as_array()
    position = np.asarray(position, dtype=np.float64).reshape(3)
    velocity = np.asarray(velocity, dtype=np.float64).reshape(-1)

    a_world = yaw_to_world(u[:2], yaw)
    for i, (lo, hi) in enumerate((fence.x, fence.y)):
        a_lo, a_hi = acceleration_bounds(position[i], velocity[i], lo, hi, fence)
        a_world[i] = min(max(a_world[i], a_lo), a_hi)
    a_world = np.clip(a_world, -fence.a_max, fence.a_max)
    ax, ay = world_to_yaw(a_world, yaw)

    z_lo, z_hi = fence.z
    vz_min = max((z_lo - position[2]) / fence.eta_z, -fence.vz_max)
    vz_max = min((z_hi - position[2]) / fence.eta_z, fence.vz_max)
    vz = min(max(u[2], vz_min), vz_max) if vz_min <= vz_max else (vz_min + vz_max) / 2.0
    wz = float(np.clip(u[3], -fence.wz_max, fence.wz_max))
    return np.array([ax, ay, vz, wz])
