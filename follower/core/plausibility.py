"""Is a vehicle's odometry physically possible? A pure check of each new sample against the last one
that passed, so that a forged or broken estimate (a speed of 1e30, 40 m/s indoors, a position that
jumps a metre between two samples) is a fault before anything is computed from it.

A sample fails when its speed exceeds `max_speed`, when its velocity changed faster than
`max_acceleration` allows since the last plausible sample (plus a fixed allowance for estimator noise),
or when its position is more than `max_jump` away from where the last plausible sample's velocity
said it would be. A failed sample is not a reference: the next one is compared with the last that
passed. After `REANCHOR_S` without a plausible sample the check starts afresh (only the speed limit
applies to the next one), so that a vehicle whose estimate really did change (an estimator reset) is
not refused for ever.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

VELOCITY_NOISE = 0.5  # m/s: velocity change allowed between any two samples, whatever their spacing
REANCHOR_S = 1.0  # s without a plausible sample: start afresh


@dataclass(frozen=True, slots=True)
class OdometryLimits:
    """Beyond these a small quadrotor cannot be (defaults: a 0.5 kg class follower flying indoors)."""

    max_speed: float = 10.0  # m/s, the norm of the 3-D velocity
    max_acceleration: float = 20.0  # m/s^2, about two g
    max_jump: float = 1.0  # m, position against where the velocity said it would be


class OdometryCheck:
    """Feed every new sample in time order: `check` returns None when it is plausible, else why not."""

    def __init__(self, limits: OdometryLimits = OdometryLimits()):
        self.limits = limits
        self.implausible = 0  # samples refused
        self._last: tuple[float, np.ndarray, np.ndarray] | None = None  # the last plausible (time, p, v)

    def reset(self) -> None:
        self._last = None

    def check(self, time: float, position, velocity) -> str | None:
        p = np.asarray(position, dtype=np.float64).reshape(3)
        v = np.asarray(velocity, dtype=np.float64).reshape(3)
        reason = self._reason(float(time), p, v)
        if reason is None:
            self._last = (float(time), p, v)
        else:
            self.implausible += 1
        return reason

    def _reason(self, t: float, p: np.ndarray, v: np.ndarray) -> str | None:
        lim = self.limits
        if not (math.isfinite(t) and np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            return "odometry is not finite"
        speed = float(np.linalg.norm(v))
        if speed > lim.max_speed:
            return f"odometry speed {speed:.3g} m/s beyond {lim.max_speed:g} m/s"
        if self._last is None:
            return None
        t0, p0, v0 = self._last
        dt = t - t0
        if dt < 0.0 or dt > REANCHOR_S:
            self._last = None  # out of order or long ago: no reference to judge by
            return None
        change = float(np.linalg.norm(v - v0))
        if change > lim.max_acceleration * dt + VELOCITY_NOISE:
            return (f"odometry velocity changed by {change:.3g} m/s in {dt * 1000:.0f} ms "
                    f"(beyond {lim.max_acceleration:g} m/s^2)")
        jump = float(np.linalg.norm(p - p0 - 0.5 * (v + v0) * dt))
        if jump > lim.max_jump:
            return f"odometry position jumped {jump:.3g} m (beyond {lim.max_jump:g} m)"
        return None
