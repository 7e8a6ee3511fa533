"""Where A1's error comes from: its R² with each pose component of M1 replaced by the truth.

    nice python -m bench a1_error_budget --policy policies/a1 --data data/test-users.h5 [--stride 3] [--json PATH]

A diagnostic (docs/learning.md cites its findings). Runs the policy's M1 (ONNX Runtime, as the daemon)
on every `--stride`-th frame of every session and feeds controller C with its pose, or with the pose
with one component (x, y, theta; x and theta) taken from the labels. Also: the bearing atan2(y, x) and
the range error, how the error splits between heads in and out of the camera's view (the share of wz's
squared error from frames whose head is outside the 80 degree field of view), and theta's error by
how far the head is turned away (|theta| bands; wrapped differences).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from bench import data_file, policy_folder, positive, standalone
from follower.core.camera import CAMERA_HFOV_DEG
from follower.core.controller import control
from follower.core.types import CONTROL_FIELDS, wrap_angle
from follower.dataset import Dataset
from follower.learn import metrics as M
from follower.policy.registry import load_policy

KIND = "diagnostic"


def r2(labels, pose, odom) -> dict[str, float]:
    return dict(zip(CONTROL_FIELDS, map(float, M.r2(labels, control(pose, odom)))))


def row(r: dict[str, float]) -> str:
    return " / ".join(f"{v:.2f}" for v in r.values())


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=policy_folder, default="policies/a1")
    parser.add_argument("--data", type=data_file, default="data/test-users.h5")
    parser.add_argument("--stride", type=positive(int), default=3)
    args = parser.parse_args(argv)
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
    figures: dict = {"frames_count": len(pose), "r2": {"as it flies": r2(labels, est, odom)}}
    print(f"{args.policy} on {len(pose)} frames of {args.data} (stride {args.stride}); R² {' / '.join(CONTROL_FIELDS)}")
    print(f"  A1 as it flies                {row(figures['r2']['as it flies'])}")
    for name, cols in (("true x", [0]), ("true y", [1]), ("true theta", [3]), ("true x and theta", [0, 3])):
        p = est.copy()
        p[:, cols] = pose[:, cols]
        figures["r2"][f"with the {name}"] = r2(labels, p, odom)
        print(f"  with the {name:<20} {row(figures['r2'][f'with the {name}'])}")
    bearing_true, bearing = np.arctan2(pose[:, 1], pose[:, 0]), np.arctan2(est[:, 1], est[:, 0])
    rng_true, rng = np.hypot(pose[:, 0], pose[:, 1]), np.hypot(est[:, 0], est[:, 1])
    inview = np.abs(bearing_true) < np.radians(CAMERA_HFOV_DEG / 2)
    wz_err = (labels[:, 3] - control(est, odom)[:, 3]) ** 2
    figures.update(
        bearing_r2=float(M.r2(bearing_true[:, None], bearing[:, None])[0]),
        range_r2=float(M.r2(rng_true[:, None], rng[:, None])[0]),
        bearing_mae_in_view_rad=float(np.abs(bearing - bearing_true)[inview].mean()),
        bearing_mae_out_of_view_rad=float(np.abs(bearing - bearing_true)[~inview].mean()),
        out_of_view_frames_pct=float(100 * (~inview).mean()),
        wz_squared_error_out_of_view_pct=float(100 * wz_err[~inview].sum() / wz_err.sum()),
        wz_in_view_r2=float(M.r2(labels[inview, 3:4], control(est, odom)[inview, 3:4])[0]))
    print(f"  bearing R² {figures['bearing_r2']:.2f}, range R² {figures['range_r2']:.2f}; bearing MAE in view "
          f"{figures['bearing_mae_in_view_rad']:.3f} rad, out of view {figures['bearing_mae_out_of_view_rad']:.3f} rad")
    print(f"  head out of view on {figures['out_of_view_frames_pct']:.1f} % of frames, "
          f"{figures['wz_squared_error_out_of_view_pct']:.0f} % of wz's squared error; wz R² on the frames in view "
          f"{figures['wz_in_view_r2']:.2f}")
    err = np.abs(wrap_angle(est[:, 3] - pose[:, 3]))
    figures["theta_bands"] = {}
    for lo, hi in ((0, 0.3), (0.3, 0.8), (0.8, 1.5), (1.5, 2.5), (2.5, np.pi + 0.01)):
        m = (np.abs(pose[:, 3]) >= lo) & (np.abs(pose[:, 3]) < hi)
        if m.any():
            figures["theta_bands"][f"{lo:.1f}-{min(hi, np.pi):.1f} rad"] = {
                "frames_pct": float(100 * m.mean()), "theta_mae_rad": float(err[m].mean())}
            print(f"  |theta| {lo:.1f}-{min(hi, np.pi):.1f} rad: {100 * m.mean():4.1f} % of frames, theta MAE {err[m].mean():.2f} rad")
    figures["range_bands"] = {}
    for lo in (0.5, 1.0, 1.5, 2.0, 2.5):
        m = (rng_true >= lo) & (rng_true < lo + 0.5)
        if m.any():
            figures["range_bands"][f"{lo:.1f}-{lo + 0.5:.1f} m"] = {
                "frames_count": int(m.sum()), "mean_estimate_m": float(rng[m].mean()),
                "mae_m": float(np.abs(rng - rng_true)[m].mean())}
            print(f"  range {lo:.1f}-{lo + 0.5:.1f} m: {m.sum():5d} frames, mean estimate {rng[m].mean():.2f} m, "
                  f"MAE {np.abs(rng - rng_true)[m].mean():.2f} m")
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
