"""Transmission artifacts on some frames, as the paper describes for the Bebop's Wi-Fi video.

Three kinds, in short bursts (a lost packet spoils a few frames until the next key frame):

- JPEG: the frame re-encoded at very low quality (blocking, colour bleeding). Encoded at twice the
  output size so that blocks look as they do after the real camera frame is shrunk to 108x60.
- macroblocks: an H.264 slice lost from some row on: blocks are smeared from the row above, shifted
  sideways, or filled with the grey-green of a decoder that lost its reference.
- frozen band: a horizontal band keeps the previous frame's pixels (the decoder reused them).

`Artifacts.apply(image)` returns the (possibly) damaged frame and the kind applied (0 = none),
drawing only from its own rng.
"""

from __future__ import annotations

import cv2
import numpy as np

NONE, JPEG, MACROBLOCKS, FROZEN = 0, 1, 2, 3
KINDS = {NONE: "none", JPEG: "jpeg", MACROBLOCKS: "macroblocks", FROZEN: "frozen"}


def jpeg(image: np.ndarray, quality: int, scale: int = 2) -> np.ndarray:
    h, w = image.shape[:2]
    big = cv2.resize(image, (w * scale, h * scale), interpolation=cv2.INTER_LINEAR) if scale > 1 else image
    ok, buf = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - cv2 always encodes a uint8 image
        return image
    out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return cv2.resize(out, (w, h), interpolation=cv2.INTER_AREA) if scale > 1 else out


def macroblocks(image: np.ndarray, rng: np.random.Generator, block: int = 4) -> np.ndarray:
    out = image.copy()
    h, w = out.shape[:2]
    row0 = int(rng.integers(0, h - block)) // block * block
    rows = int(rng.integers(1, max(2, (h - row0) // block + 1)))
    mode = int(rng.integers(3))
    for by in range(row0, min(h, row0 + rows * block), block):
        for bx in range(0, w, block):
            if rng.random() > 0.7:
                continue
            cell = out[by : by + block, bx : bx + block]
            if mode == 0 and by >= block:  # smear the row above down
                cell[:] = out[by - 1 : by, bx : bx + block]
            elif mode == 1:  # displaced block
                sx = int(np.clip(bx + rng.integers(-3, 4) * block, 0, w - block))
                cell[:] = image[by : by + block, sx : sx + cell.shape[1]][:, : cell.shape[1]]
            else:  # flat decoder colour
                cell[:] = (np.array([90, 120, 80]) + rng.integers(-20, 20, 3)).astype(np.uint8)
    return out


def frozen_band(image: np.ndarray, previous: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    out = image.copy()
    h = out.shape[0]
    top = int(rng.integers(0, h - 6))
    height = int(rng.integers(6, max(7, h - top)))
    out[top : top + height] = previous[top : top + height]
    return out


class Artifacts:
    """Damages some frames in bursts. rate: bursts per second; about `rate * mean burst` of frames hit."""

    def __init__(self, rng: np.random.Generator, *, rate: float = 0.15, fps: float = 30.0, weights=(0.4, 0.35, 0.25)):
        self.rng = rng
        self.p_start = rate / fps
        self.weights = np.asarray(weights, dtype=np.float64) / np.sum(weights)
        self._left = 0
        self._kind = NONE
        self._quality = 10
        self._previous: np.ndarray | None = None

    def apply(self, image: np.ndarray) -> tuple[np.ndarray, int]:
        rng = self.rng
        if self._left == 0 and rng.random() < self.p_start:
            self._kind = int(rng.choice([JPEG, MACROBLOCKS, FROZEN], p=self.weights))
            self._left = int(rng.integers(1, 10))
            self._quality = int(rng.integers(3, 20))
        kind = NONE
        out = image
        if self._left > 0:
            self._left -= 1
            kind = self._kind
            if kind == JPEG:
                out = jpeg(image, self._quality)
            elif kind == MACROBLOCKS:
                out = macroblocks(image, rng)
            elif kind == FROZEN and self._previous is not None:
                out = frozen_band(image, self._previous, rng)
            else:
                kind = NONE
        self._previous = out
        return out, kind
