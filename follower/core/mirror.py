"""The left-right mirror of a frame, and what it does to the quantities beside it.

Mirroring the image about its vertical centre line mirrors the world about the drone's x-z plane:
the head's y and yaw theta, the drone's vy, and the commands ay and wz change sign; x, z, vx, ax and
vz do not; an M1's view probabilities swap left and right (follower.core.view). Training mirrors
frames to augment (follower.learn.train.flip); a policy whose manifest says `mirror_average` runs its
network (M1, or A2's M2) on each frame and on its mirror, and averages the two answers.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from follower.core.view import mirror_view

# The columns that change sign under the mirror, per array.
FLIPPED_COLUMNS: dict[str, tuple[int, ...]] = {"pose": (1, 3), "odom": (1,), "control": (1, 3)}


def mirror_images(images: np.ndarray) -> np.ndarray:
    """A batch of frames (N, H, W, 3), each mirrored left-right (a view, not a copy)."""
    return images[:, :, ::-1]


def mirror(values: np.ndarray, array: str) -> np.ndarray:
    """`values` (..., width) of `array` ("pose", "odom", "control") as the mirrored world has them."""
    out = np.array(values, copy=True)
    out[..., list(FLIPPED_COLUMNS[array])] *= -1
    return out


def average_poses(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The mean of two pose estimates (..., 4) of the same head: x, y, z averaged, theta as the mean
    direction (so 3.1 and -3.1 average to pi, not 0)."""
    out = (np.asarray(a, np.float64) + np.asarray(b, np.float64)) / 2
    out[..., 3] = np.arctan2(np.sin(a[..., 3]) + np.sin(b[..., 3]), np.cos(a[..., 3]) + np.cos(b[..., 3]))
    return out


def mirror_averaged(estimate: Callable[[np.ndarray], dict[str, np.ndarray]], images: np.ndarray) -> dict[str, np.ndarray]:
    """`estimate` (frames (N, H, W, 3) -> M1's outputs: "pose" (N, 4), and "view" (N, 3) where M1 has
    it) run once on the frames and their mirror images together, the mirrored half mirrored back and
    averaged with the other: the same outputs, float64."""
    n = len(images)
    out = estimate(np.concatenate([images, mirror_images(images)]))
    return average_mirrored({k: v[:n] for k, v in out.items()}, {k: v[n:] for k, v in out.items()})


def average_mirrored(outputs: dict[str, np.ndarray], mirrored: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A network's outputs on frames (M1's "pose" and/or "view", M2's "control"), averaged with its
    outputs on their mirror images mirrored back: the same outputs, float64."""
    averaged = {}
    if "pose" in outputs:
        averaged["pose"] = average_poses(np.asarray(outputs["pose"], np.float64),
                                         mirror(np.asarray(mirrored["pose"], np.float64), "pose"))
    if "view" in outputs:
        averaged["view"] = (np.asarray(outputs["view"], np.float64) + mirror_view(np.asarray(mirrored["view"], np.float64))) / 2
    if "control" in outputs:
        averaged["control"] = (np.asarray(outputs["control"], np.float64)
                               + mirror(np.asarray(mirrored["control"], np.float64), "control")) / 2
    return averaged


def mirror_averaged_control(run: Callable[[np.ndarray, np.ndarray], np.ndarray], images: np.ndarray,
                            odom: np.ndarray) -> np.ndarray:
    """An end-to-end network's control `run(frames, odom)` -> (N, 4) for frames (N, H, W, 3) and
    odometry (N, 2), averaged with its control for the mirrored frames and odometry, mirrored back:
    (N, 4) float64, in one run of 2N. The average answers a mirrored world mirrored, exactly."""
    n = len(images)
    odom = np.asarray(odom)
    u = run(np.concatenate([images, mirror_images(images)]), np.concatenate([odom, mirror(odom, "odom")]).astype(odom.dtype))
    return average_mirrored({"control": u[:n]}, {"control": u[n:]})["control"]
