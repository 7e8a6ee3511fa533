"""Controller C: head pose + drone velocity -> control. It generates the training labels.

This follows the authors' published code, which is what produced the paper's labels:

1. target point  p = (x, y, z) - distance * (cos theta, sin theta, 0)   (target height = head height)
2. desired velocity  v_bar = (p - delay * v) / eta ;  vz = v_bar_z  (climb rate is not clipped)
3. horizontal v_bar_xy clipped by its norm to v_max
4. (ax, ay) = clip((v_bar_xy - v) / tau, +-a_max), per component
5. wz = clip(atan2(y, x) / tau, +-w_max): the azimuth of the head, not of p

Differences from the paper's text (section III), kept deliberately because the labels came from the code:
- the paper clips the acceleration by its norm; the code clips each component;
- the paper turns towards the target point p; the code turns towards the head itself, so the drone
  keeps facing the user while it flies around them;
- the paper writes no delay term; the code subtracts delay * v to compensate latency (0 for labels);
- the code commands the Bebop in its own units (a / 2.83 for tilt, wz as a fraction of 1.75 rad/s);
  here the core stays in SI and the Bebop link adapter converts.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

# Defaults of the authors' published code.
DISTANCE = 1.5  # m, how far in front of the head to hover
TAU = 0.5  # s, time constant to reach the desired velocity / heading
ETA = 1.0  # s, time constant to reach the target point
DELAY = 0.0  # s, latency compensation (0 for labels)
V_MAX = 1.5  # m/s, horizontal speed limit
A_MAX = 1.0  # m/s^2, per-component horizontal acceleration limit
W_MAX = 2.0  # rad/s, yaw-rate limit


class ControllerParams(BaseModel):
    """Parameters of controller C, used by A1 and for labels: a policy's manifest and the config file's
    [controller] section both read them (strict, as the config: no numbers from strings, nothing infinite)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    distance: float = Field(DISTANCE, ge=0.3, le=10.0, description="how far in front of the head to hover",
                            json_schema_extra={"unit": "m"})
    tau: float = Field(TAU, ge=0.01, le=10.0, description="time constant to reach the desired velocity / heading",
                       json_schema_extra={"unit": "s"})
    eta: float = Field(ETA, ge=0.01, le=10.0, description="time constant to reach the target point",
                       json_schema_extra={"unit": "s"})
    delay: float = Field(DELAY, ge=0.0, le=2.0, description="latency compensation", json_schema_extra={"unit": "s"})
    v_max: float = Field(V_MAX, ge=0.01, le=10.0, description="horizontal speed limit", json_schema_extra={"unit": "m/s"})
    a_max: float = Field(A_MAX, ge=0.01, le=10.0, description="per-component horizontal acceleration limit",
                         json_schema_extra={"unit": "m/s^2"})
    w_max: float = Field(W_MAX, ge=0.01, le=10.0, description="yaw-rate limit", json_schema_extra={"unit": "rad/s"})


def control(
    pose,
    velocity,
    *,
    distance: float = DISTANCE,
    tau: float = TAU,
    eta: float = ETA,
    delay: float = DELAY,
    v_max: float = V_MAX,
    a_max: float = A_MAX,
    w_max: float = W_MAX,
) -> np.ndarray:
    """Controller C, vectorised.

    pose: (..., 4) = (x, y, z, theta), head relative to the drone in its yaw frame.
    velocity: (..., 2) = (vx, vy), drone velocity in the same frame.
    Returns (..., 4) = (ax, ay, vz, wz) in SI units. Leading dimensions broadcast.
    """
    pose = np.asarray(pose, dtype=np.float64)
    velocity = np.asarray(velocity, dtype=np.float64)
    if pose.shape[-1:] != (4,):
        raise ValueError(f"pose must have shape (..., 4), got {pose.shape}")
    if velocity.shape[-1:] != (2,):
        raise ValueError(f"velocity must have shape (..., 2), got {velocity.shape}")
    if tau <= 0 or eta <= 0:
        raise ValueError(f"tau and eta must be positive, got tau={tau}, eta={eta}")

    x, y, z, theta = np.moveaxis(pose, -1, 0)
    vx, vy = np.moveaxis(velocity, -1, 0)

    # 1. Target point: `distance` in front of the face, at head height.
    px = x - distance * np.cos(theta)
    py = y - distance * np.sin(theta)

    # 2. Desired velocity to reach it in eta seconds, from where the drone will be after `delay`.
    dvx = (px - delay * vx) / eta
    dvy = (py - delay * vy) / eta
    vz = z / eta

    # 3. Limit the horizontal speed by its norm (keeps the direction).
    speed = np.hypot(dvx, dvy)
    scale = np.where(speed > v_max, v_max / np.maximum(speed, 1e-12), 1.0)
    dvx, dvy = dvx * scale, dvy * scale

    # 4. Acceleration to reach the desired velocity in tau seconds, clipped per component.
    ax = np.clip((dvx - vx) / tau, -a_max, a_max)
    ay = np.clip((dvy - vy) / tau, -a_max, a_max)

    # 5. Turn towards the head.
    wz = np.clip(np.arctan2(y, x) / tau, -w_max, w_max)

    out = np.stack(np.broadcast_arrays(ax, ay, vz, wz), axis=-1)
    return out
