"""The front camera's pinhole model: where a point in the drone's yaw frame lands in the picture.

One model for everything that maps between the head's pose and pixels: the simulator's renderer and
labels, the overlay drawn on a real camera's frames, and the view head's bearing limit. The camera is
digitally stabilised (level, looking along the drone's yaw), with square pixels.
"""

from __future__ import annotations

import math

import numpy as np

from follower.core.types import IMAGE_SHAPE

CAMERA_HFOV_DEG = 80.0  # horizontal field of view of the stabilised front camera (the Bebop 2's, and the simulator's)


def focal_length_px(width: int = IMAGE_SHAPE[1], hfov_deg: float = CAMERA_HFOV_DEG) -> float:
    return (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)


def vertical_fov_deg(width: int = IMAGE_SHAPE[1], height: int = IMAGE_SHAPE[0], hfov_deg: float = CAMERA_HFOV_DEG) -> float:
    """The vertical field of view (what MuJoCo's `fovy` wants) for square pixels."""
    return math.degrees(2.0 * math.atan((height / 2.0) / focal_length_px(width, hfov_deg)))


def project(point_rel, width: int = IMAGE_SHAPE[1], height: int = IMAGE_SHAPE[0], hfov_deg: float = CAMERA_HFOV_DEG):
    """Pixel (u, v) of a point given in the drone's yaw frame (x forward, y left, z up).

    u grows to the right, v downwards, (0, 0) is the top-left corner of the top-left pixel. Returns
    None for points behind the camera. Works on (..., 3) arrays too (NaN where behind).
    """
    p = np.asarray(point_rel, dtype=np.float64)
    f = focal_length_px(width, hfov_deg)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(x > 1e-6, width / 2.0 - f * y / x, np.nan)
        v = np.where(x > 1e-6, height / 2.0 - f * z / x, np.nan)
    if p.ndim == 1:
        return None if not np.isfinite(u) else (float(u), float(v))
    return np.stack([u, v], axis=-1)
