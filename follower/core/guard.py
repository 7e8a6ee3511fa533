"""The runaway guard: M1's range is acted on only within the distances it was trained on.

A network asked about a head farther (or nearer) than any it learnt from answers from the edge of what it
knows, often nearer than the truth: the drone would then back away from a user who is already too far,
and the error would grow as it flew (a runaway). Bringing the range back into the trained interval
keeps the bearing, so the drone still faces the user and, beyond the far edge, closes on them.
"""

from __future__ import annotations

import numpy as np


def clamp_range(pose: np.ndarray, min_m: float, max_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses (..., 4) = x, y, z, theta with the range sqrt(x² + y²) clamped into [min_m, max_m], bearing,
    z and theta unchanged; and whether each was clamped."""
    pose = np.asarray(pose, dtype=np.float64)
    r = np.hypot(pose[..., 0], pose[..., 1])
    target = np.clip(r, min_m, max_m)
    clamped = target != r
    scale = np.where(r > 1e-9, target / np.maximum(r, 1e-9), 1.0)
    out = pose.copy()
    out[..., 0] = np.where(r > 1e-9, pose[..., 0] * scale, target)  # no bearing at r = 0: straight ahead
    out[..., 1] = pose[..., 1] * scale
    return out, clamped
