"""Where A1's error comes from: its R² with each of M1's pose components replaced by the truth, and how
the error splits between heads in and out of the camera's view.

    nice .venv/bin/python -m bench.a1_error_budget --policy policies/a1 --data data/test-users.h5 [--stride 3]

Runs the policy's M1 (ONNX Runtime, as the daemon) on every `--stride`-th frame of every session and
feeds controller C with its pose, or with the pose with one component (x, y, theta; x and theta) taken
from the labels. Also: the bearing atan2(y, x) and the range error, the share of wz's squared error
from frames whose head is outside the 80 degree field of view, and theta's error by how far the head
is turned away (|theta| bands; wrapped differences).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from follower.core.controller import control
from follower.core.types import CONTROL_FIELDS, wrap_angle
from follower.learn import metrics as M
from follower.dataset import Dataset
from follower.policy.registry import load_policy
from follower.core.camera import CAMERA_HFOV_DEG


def r2_row(labels, pose, odom) -> str:
    r = M.r2(labels, control(pose, odom))
    return " / ".join(f"{v:.2f}" for v in r)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=Path, default=Path("policies/a1"))
    parser.add_argument("--data", type=Path, default=Path("data/test-users.h5"))
    parser.add_argument("--stride", type=int, default=3)
    args = parser.parse_args()
    policy = load_policy(args.policy)
    if policy.manifest.approach != "A1":
        parser.error(f"{args.policy} is {policy.manifest.approach}, not A1")
    est, pose, odom, labels = [], [], [], []
    with Dataset(args.data) as ds:
        for s in ds.sessions:
            rows = slice(None, None, args.stride)
            image, o = ds.read(s, "image", rows), ds.read(s, "odom", rows)
            for i in range(0, len(image), 256):
                est.append(policy.infer(image[i:i + 256], o[i:i + 256]).pose)
            pose.append(ds.read(s, "pose", rows))
            odom.append(o)
            labels.append(ds.read(s, "control", rows))
    est, pose, odom, labels = (np.concatenate(a).astype(np.float64) for a in (est, pose, odom, labels))
    print(f"{args.policy} on {len(pose)} frames of {args.data} (stride {args.stride}); R² {' / '.join(CONTROL_FIELDS)}")
    print(f"  A1 as it flies                {r2_row(labels, est, odom)}")
    for name, cols in (("true x", [0]), ("true y", [1]), ("true theta", [3]), ("true x and theta", [0, 3])):
        p = est.copy()
        p[:, cols] = pose[:, cols]
        print(f"  with the {name:<20} {r2_row(labels, p, odom)}")
    bearing_true, bearing = np.arctan2(pose[:, 1], pose[:, 0]), np.arctan2(est[:, 1], est[:, 0])
    rng_true, rng = np.hypot(pose[:, 0], pose[:, 1]), np.hypot(est[:, 0], est[:, 1])
    inview = np.abs(bearing_true) < np.radians(CAMERA_HFOV_DEG / 2)
    wz_err = (labels[:, 3] - control(est, odom)[:, 3]) ** 2
    print(f"  bearing R² {M.r2(bearing_true[:, None], bearing[:, None])[0]:.2f}, range R² "
          f"{M.r2(rng_true[:, None], rng[:, None])[0]:.2f}; bearing MAE in view "
          f"{np.abs(bearing - bearing_true)[inview].mean():.3f} rad, out of view {np.abs(bearing - bearing_true)[~inview].mean():.3f} rad")
    print(f"  head out of view on {100 * (~inview).mean():.1f} % of frames, {100 * wz_err[~inview].sum() / wz_err.sum():.0f} % "
          f"of wz's squared error; wz R² on the frames in view {M.r2(labels[inview, 3:4], control(est, odom)[inview, 3:4])[0]:.2f}")
    err = np.abs(wrap_angle(est[:, 3] - pose[:, 3]))
    for lo, hi in ((0, 0.3), (0.3, 0.8), (0.8, 1.5), (1.5, 2.5), (2.5, np.pi + 0.01)):
        m = (np.abs(pose[:, 3]) >= lo) & (np.abs(pose[:, 3]) < hi)
        if m.any():
            print(f"  |theta| {lo:.1f}-{min(hi, np.pi):.1f} rad: {100 * m.mean():4.1f} % of frames, theta MAE {err[m].mean():.2f} rad")
    for lo in (0.5, 1.0, 1.5, 2.0, 2.5):
        m = (rng_true >= lo) & (rng_true < lo + 0.5)
        if m.any():
            print(f"  range {lo:.1f}-{lo + 0.5:.1f} m: {m.sum():5d} frames, mean estimate {rng[m].mean():.2f} m, "
                  f"MAE {np.abs(rng - rng_true)[m].mean():.2f} m")


if __name__ == "__main__":
    main()
