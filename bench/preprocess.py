"""follower.video.preprocess against OpenCV's direct INTER_AREA resize, interleaved in one process, one thread.

    python -m bench preprocess [--rounds 3000] [--sizes 640x480 856x480 1280x720] [--json PATH]

For each camera size prints p50/p99 of both (the BGR->RGB swap included in both) and how far apart their
outputs are (largest difference in levels, share of values that differ) on a natural-looking frame
(smooth colour fields with noise) and on pure noise.
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np

from bench import frame_size, positive, standalone
from follower.core.types import IMAGE_SHAPE
from follower.video.preprocess import preprocess

ROWS, COLS, _ = IMAGE_SHAPE


def direct(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(cv2.resize(frame, (COLS, ROWS), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)


def frames(width: int, height: int, rng) -> dict[str, np.ndarray]:
    smooth = cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), (width, height), interpolation=cv2.INTER_CUBIC)
    natural = np.clip(smooth.astype(np.int16) + rng.integers(-12, 13, smooth.shape), 0, 255).astype(np.uint8)
    return {"natural": natural, "noise": rng.integers(0, 256, (height, width, 3), dtype=np.uint8)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=positive(int), default=3000)
    ap.add_argument("--sizes", nargs="+", type=frame_size, default=[(640, 480), (856, 480), (1280, 720)])
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    print("| camera | frame | direct INTER_AREA p50 / p99 | preprocess p50 / p99 | speed-up (p50) | max diff | values differing |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    results = {}
    for width, height in args.sizes:
        for name, frame in frames(width, height, rng).items():
            diff = np.abs(preprocess(frame).astype(int) - direct(frame))
            times = {"direct": [], "preprocess": []}
            for _ in range(args.rounds):
                for label, fn in (("direct", direct), ("preprocess", preprocess)):
                    t0 = cv2.getTickCount()
                    fn(frame)
                    times[label].append(1000.0 * (cv2.getTickCount() - t0) / cv2.getTickFrequency())
            (d50, d99), (p50, p99) = (np.percentile(times[k], [50, 99]) for k in ("direct", "preprocess"))
            print(f"| {width}x{height} | {name} | {d50:.3f} / {d99:.3f} ms | {p50:.3f} / {p99:.3f} ms | {d50 / p50:.2f}x "
                  f"| {diff.max()} | {100 * (diff > 0).mean():.3f} % |")
            results[f"{width}x{height} {name}"] = {
                "direct_p50_ms": d50, "direct_p99_ms": d99, "preprocess_p50_ms": p50, "preprocess_p99_ms": p99,
                "speedup_p50_x": d50 / p50, "max_diff_levels": int(diff.max()), "differing_fraction": float((diff > 0).mean())}
    return results


if __name__ == "__main__":
    sys.exit(standalone(__file__))
