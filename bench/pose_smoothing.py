"""Would a low-pass filter on M1's pose help A1? Its R² with a causal exponential average of the pose.

    nice python -m bench pose_smoothing --policy policies/a1 --data data/test-users.h5 [--json PATH]

A diagnostic (docs/learning.md cites its figures). Runs the policy's M1 (ONNX Runtime, as the daemon)
on every frame of every session, in order, then feeds controller C with
p_k = alpha * pose_k + (1 - alpha) * p_(k-1) per session (x, y, z averaged as numbers, theta on the
circle) for each alpha; alpha 1 is A1 as it flies. The labels are the
per-frame controller-C labels, so a filter that lags costs what it would cost in flight. Also prints
theta's mean absolute error (wrapped).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from bench import data_file, policy_folder, standalone
from follower.core.controller import control
from follower.core.types import CONTROL_FIELDS, wrap_angle
from follower.learn import metrics as M
from follower.dataset import Dataset
from follower.policy.registry import load_policy

KIND = "diagnostic"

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


def alpha(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number in (0, 1]") from None
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text}: expected a number in (0, 1]")
    return value


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=policy_folder, default="policies/a1")
    parser.add_argument("--data", type=data_file, default="data/test-users.h5")
    parser.add_argument("--alphas", type=alpha, nargs="+", default=[1.0, 0.7, 0.5, 0.3, 0.2, 0.1])
    args = parser.parse_args(argv)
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
    figures = {"frames_count": len(truth), "sessions_count": len(sessions), "by_alpha": {}}
    for a in args.alphas:
        est = np.concatenate([smooth(x[0], a) for x in sessions])
        r = M.r2(labels, control(est, odom))
        mae = np.abs(wrap_angle(est[:, 3] - truth[:, 3])).mean()
        figures["by_alpha"][f"{a:g}"] = {"r2": dict(zip(CONTROL_FIELDS, map(float, r))), "theta_mae_rad": float(mae)}
        print(f"  alpha {a:4.2f}: {' / '.join(f'{v:.3f}' for v in r)}   theta MAE {mae:.3f} rad")
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
