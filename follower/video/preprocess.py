"""The single resize from a camera frame to a policy input, shared by data generation, import,
training, evaluation and the daemon, so that what a model was trained on is what it sees in flight.

INTER_AREA, because cameras deliver 640x480 to 856x480 and the policy sees 108x60: a 6-8x shrink that
INTER_LINEAR aliases badly. It costs about 1.6 ms per 640x480 frame here (shared/notes/MEASURED.md),
5% of a 30 Hz tick. Policy manifests record it as `resize = "area"`.
"""

from __future__ import annotations

import cv2
import numpy as np

from follower.core.types import IMAGE_SHAPE

RESIZE = "area"
_INTERPOLATION = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR}


def preprocess(frame: np.ndarray, *, color: str = "bgr", resize: str = RESIZE) -> np.ndarray:
    """Camera frame (H, W, 3) uint8 in `color` order ('bgr' from OpenCV, 'rgb') -> (60, 108, 3) RGB uint8."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 frame, got {frame.shape} {frame.dtype}")
    if color not in ("bgr", "rgb"):
        raise ValueError(f"color must be 'bgr' or 'rgb', got {color!r}")
    rows, cols, _ = IMAGE_SHAPE
    if frame.shape[:2] != (rows, cols):
        frame = cv2.resize(frame, (cols, rows), interpolation=_INTERPOLATION[resize])
    if color == "bgr":
        frame = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(frame)
