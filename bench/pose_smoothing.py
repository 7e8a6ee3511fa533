"""Would a low-pass filter on M1's pose help A1? Its R² with a causal exponential average of the pose.

    nice .venv/bin/python -m bench.pose_smoothing --policy policies/a1 --data data/test-users.h5

Runs the policy's M1 (ONNX Runtime, as the daemon) on every frame of every session, in order, then
feeds controller C with p_k = alpha * pose_k + (1 - alpha) * p_(k-1) per session (x, y, z averaged
as numbers, theta on the circle) for each alpha; alpha 1 is A1 as it flies. The labels are the
per-frame controller-C labels, so a filter that lags costs what it would cost in flight. Also prints
theta's mean absolute error (wrapped).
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


def smooth(pose: np.ndarray, alpha: float) -> np.ndarray:
    """Causal exponential average of (N, 4) poses; theta through its cosine and sine."""
    out = pose.copy()
    c, s = np.cos(pose[:, 3]), np.sin(pose[:, 3])
    for k in range(1, len(pose)):
        out[k, :3] = alpha * pose[k, :3] + (1 - alpha) * out[k - 1, :3]
        c[k] = alpha * c[k] + (1 - alpha) * c[k - 1]
        s[k] = alpha * s[k] + (1 - alpha) * s[k - 1]
    out[:, 3] = np.arctan2(s, c)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=Path, default=Path("policies/a1"))
    parser.add_argument("--data", type=Path, default=Path("data/test-users.h5"))
    parser.add_argument("--alphas", type=float, nargs="+", default=[1.0, 0.7, 0.5, 0.3, 0.2, 0.1])
    args = parser.parse_args()
    policy = load_policy(args.policy)
    if policy.manifest.approach != "A1":
        parser.error(f"{args.policy} is {policy.manifest.approach}, not A1")
    sessions = []
    with Dataset(args.data) as ds:
        for s in ds.sessions:
            image, odom = ds.read(s, "image"), ds.read(s, "odom")
            est = np.concatenate([policy.infer(image[i:i + 512], odom[i:i + 512]).pose for i in range(0, len(image), 512)])
            sessions.append(tuple(a.astype(np.float64) for a in (est, ds.read(s, "pose"), odom, ds.read(s, "control"))))
    truth, odom, labels = (np.concatenate([x[i] for x in sessions]) for i in (1, 2, 3))
    print(f"{args.policy} on {len(truth)} frames of {args.data}, {len(sessions)} sessions; A1 R² {' / '.join(CONTROL_FIELDS)}")
    for alpha in args.alphas:
        est = np.concatenate([smooth(x[0], alpha) for x in sessions])
        r = M.r2(labels, control(est, odom))
        mae = np.abs(wrap_angle(est[:, 3] - truth[:, 3])).mean()
        print(f"  alpha {alpha:4.2f}: {' / '.join(f'{v:.3f}' for v in r)}   theta MAE {mae:.3f} rad")


if __name__ == "__main__":
    main()
