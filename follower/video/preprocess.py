"""The single resize from a camera frame to a policy input, shared by data generation, import,
training, evaluation and the daemon, so that what a model was trained on is what it sees in flight.

INTER_AREA, because cameras deliver 640x480 to 856x480 and the policy sees 108x60: a 6-8x shrink that
INTER_LINEAR aliases badly. Policy manifests record it as `resize = "area"`.

Area resampling is separable, and camera heights (480, 720, 1080) are whole multiples of the policy's
60 rows. So the rows are summed first, in integers (exact), and OpenCV's area resize then runs on a
picture 8x smaller, in float: several times faster than the direct resize (bench/preprocess.py measures
both and how far apart they are; BENCHMARKS.md has the figures). The result is OpenCV's direct
INTER_AREA up to float rounding: at most 1 level apart, on a tiny share of the values. Other sizes
take OpenCV's direct resize.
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
    if resize not in _INTERPOLATION:
        raise ValueError(f"resize must be one of {sorted(_INTERPOLATION)}, got {resize!r}")
    rows, cols, _ = IMAGE_SHAPE
    if frame.shape[:2] != (rows, cols):
        if resize == "area" and _rows_divide(frame.shape, rows, cols):
            frame = _area_by_rows(frame, rows, cols)
        else:
            frame = cv2.resize(frame, (cols, rows), interpolation=_INTERPOLATION[resize])
    if color == "bgr":
        frame = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(frame)


def _rows_divide(shape, rows: int, cols: int) -> bool:
    """The fast path's condition: a shrink (never a stretch, where INTER_AREA is not an average) whose
    row factor is a whole number."""
    height, width = shape[:2]
    return height > rows and height % rows == 0 and width >= cols


def _area_by_rows(frame: np.ndarray, rows: int, cols: int) -> np.ndarray:
    height, width, channels = frame.shape
    k = height // rows
    # Sums of k rows: exact in uint16 up to k = 257, in uint32 beyond.
    summed = np.add.reduce(frame.reshape(rows, k, width * channels), axis=1,
                           dtype=np.uint16 if k * 255 <= 0xFFFF else np.uint32)
    summed = summed.astype(np.float32).reshape(rows, width, channels)
    if width != cols:
        summed = cv2.resize(summed, (cols, rows), interpolation=cv2.INTER_AREA)
    # The mean of the k rows, rounded to the nearest level as OpenCV's own uint8 resize does.
    return cv2.convertScaleAbs(summed, alpha=1.0 / k)
