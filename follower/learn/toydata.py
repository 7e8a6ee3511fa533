"""A tiny, learnable stand-in for the synthetic dataset, for tests and benchmarks.

Each frame shows one disc on a plain background: its column follows the head's bearing y/x, its row the
height z, its radius 1/x, and a bar beside it the head's yaw theta; so a network can learn the pose from
the image in a few epochs, and the flip augmentation stays consistent (mirroring the image mirrors y and
theta). Odometry is the true velocity plus noise; labels come from controller C, as in the real generator.
Written with the real schema (follower.dataset.write_dataset).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from follower.core import controller
from follower.core.types import IMAGE_SHAPE
from follower.core.motion import RATE_HZ
from follower.dataset import Session, write_dataset


def toy_session(name: str, n: int, seed: int, *, wide: bool = False) -> Session:
    """`wide`: bearings up to 60 degrees, a third of the heads out of the 80 degree view, drawn as a disc
    cut by the image's edge on their side (the body a real camera still sees), for the view head."""
    rng = np.random.default_rng(seed)
    rows, cols, _ = IMAGE_SHAPE
    x = rng.uniform(1.0, 2.5, n)
    y = x * (np.tan(np.radians(rng.uniform(-60, 60, n))) if wide else rng.uniform(-0.45, 0.45, n))
    z = rng.uniform(-0.4, 0.4, n)
    theta = rng.uniform(-1.2, 1.2, n)
    pose = np.stack([x, y, z, theta], axis=1).astype(np.float32)
    velocity = rng.normal(0.0, 0.4, (n, 2)).astype(np.float32)
    odom = (velocity + rng.normal(0.0, 0.05, (n, 2))).astype(np.float32)
    control = controller.control(pose, velocity).astype(np.float32)
    background = rng.integers(40, 90, 3)
    image = np.empty((n, rows, cols, 3), np.uint8)
    for i in range(n):
        frame = np.empty((rows, cols, 3), np.uint8)
        frame[:] = background
        cx = int(round(cols / 2 - (y[i] / x[i]) * cols))  # y left -> disc to the left
        cy = int(round(rows / 2 - z[i] * rows))
        r = int(round(9 / x[i]))
        if wide:  # at most half out of the image
            cx = int(np.clip(round(cols / 2 - np.degrees(np.arctan2(y[i], x[i])) / 40 * cols / 2), 0, cols - 1))
        cv2.circle(frame, (cx, cy), r, (230, 190, 150), -1)
        # the yaw bar: leans left/right with theta
        dx = int(round(np.sin(theta[i]) * 2 * r))
        cv2.line(frame, (cx, cy + r + 2), (cx - dx, cy + r + 2), (40, 200, 40), 2)
        image[i] = frame
    image = np.clip(image.astype(np.int16) + rng.integers(-6, 7, image.shape), 0, 255).astype(np.uint8)
    t = np.arange(n, dtype=np.float64) / RATE_HZ
    return Session(name, image, pose, odom, velocity, control, t, attrs={"generator": "toydata", "seed": seed})


def write_toy_dataset(path: str | Path, *, sessions: int = 4, frames: int = 32, test: int = 1, seed: int = 0,
                      wide: bool = False) -> Path:
    """`sessions` sessions of `frames` frames; the last `test` of them are the file's test sessions."""
    names = [f"s{i:02d}" for i in range(sessions)]
    attrs = {"generator": "toydata", "test_sessions": json.dumps(names[sessions - test :])}
    return write_dataset(path, (toy_session(n, frames, seed * 1000 + i, wide=wide) for i, n in enumerate(names)), attrs)
