"""Would a calibration of M1's pose, fitted on people M1 never saw, help A1?

    nice python -m bench pose_calibration --policy policies/a1 --data data/fresh-40b.h5 [--test data/test-users.h5] [--json PATH]

A3's M3 learns the control from M1's estimates on unseen users and so corrects M1's systematic errors
on new people; controller C cannot. This fits maps pose_est -> pose on `--data` (users the M1 never
trained on): "affine pose" by least squares on the pose; "affine control" an affine map trained so
that controller C on the mapped pose matches the control labels (the sum of 1 - R², as the r2 control
loss); "bearing gain" the same with only a gain on y. Each is fitted on the training users of the
file's user split (`--val-sessions`, the split M3 validates on) and reported on its held-out users,
then on `--test` (every session). M1 runs through ONNX Runtime, as the daemon runs it; its poses are
cached in runs/pose_calibration/.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import numpy as np

from bench import data_file, policy_folder, positive, standalone
from follower.core.controller import control
from follower.core.types import CONTROL_FIELDS
from follower.learn import metrics as M
from follower.dataset import Dataset, split
from follower.policy.registry import load_policy

KIND = "diagnostic"

def poses(policy, path: Path, sessions, stride: int, cache: Path) -> dict[str, np.ndarray]:
    key = hashlib.sha256(f"{policy.folder.resolve()}|{policy.manifest.models['m1'].sha256}|{policy.manifest.mirror_average}|{path.resolve()}|{sessions}|{stride}".encode()).hexdigest()[:16]
    file = cache / f"{key}.npz"
    if file.exists():
        return dict(np.load(file))
    out = {k: [] for k in ("est", "pose", "odom", "control")}
    with Dataset(path) as ds:
        for s in sessions:
            sl = slice(0, ds.session_length(s), stride)
            image, odom = ds.read(s, "image", sl), ds.read(s, "odom", sl)
            out["est"].append(np.concatenate([policy.infer(image[i:i + 512], odom[i:i + 512]).pose
                                              for i in range(0, len(image), 512)]))
            out["pose"].append(ds.read(s, "pose", sl))
            out["odom"].append(odom)
            out["control"].append(ds.read(s, "control", sl))
    arrays = {k: np.concatenate(v).astype(np.float64) for k, v in out.items()}
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(file, **arrays)
    return arrays


def affine_pose(train) -> np.ndarray:
    X = np.c_[train["est"], np.ones(len(train["est"]))]
    W, *_ = np.linalg.lstsq(X, train["pose"], rcond=None)
    return W


def fit_control(train, gain_only: bool, steps: int = 600) -> np.ndarray:
    import torch

    from follower.learn.control_loss import make_control_loss

    est, odom, labels = (torch.tensor(train[k], dtype=torch.float32) for k in ("est", "odom", "control"))
    loss_fn = make_control_loss(1.0, "r2", labels)
    W = torch.zeros(5, 4)
    W[:4] = torch.eye(4)
    W.requires_grad_(not gain_only)
    gain = torch.ones(1, requires_grad=True)
    opt = torch.optim.Adam([gain] if gain_only else [W], lr=1e-2)
    X = torch.cat([est, torch.ones(len(est), 1)], 1)
    for _ in range(steps):
        if gain_only:
            mapped = est * torch.stack([torch.ones(()), gain[0], torch.ones(()), torch.ones(())])
        else:
            mapped = X @ W
        loss = loss_fn(mapped, odom, labels).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    if gain_only:
        W = torch.zeros(5, 4)
        W[:4] = torch.diag(torch.tensor([1.0, float(gain.detach()), 1.0, 1.0]))
    return W.detach().numpy().astype(np.float64)


def a1_r2(arrays, W: np.ndarray | None) -> np.ndarray:
    est = arrays["est"] if W is None else np.c_[arrays["est"], np.ones(len(arrays["est"]))] @ W
    return M.r2(arrays["control"], control(est, arrays["odom"]))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", type=policy_folder, default="policies/a1")
    ap.add_argument("--data", type=data_file, default="data/fresh-40b.h5", help="users the M1 never trained on")
    ap.add_argument("--val-sessions", type=positive(int), default=6)
    ap.add_argument("--test", type=data_file, default="data/test-users.h5")
    ap.add_argument("--stride", type=positive(int), default=2)
    ap.add_argument("--cache", type=Path, default=Path("runs/pose_calibration"))
    args = ap.parse_args(argv)
    policy = load_policy(args.policy)
    with Dataset(args.data) as ds:
        sp = split(ds, val_mode="sessions", val_sessions=args.val_sessions)
    with Dataset(args.test) as ds:
        test_sessions = ds.sessions
    train = poses(policy, args.data, [s for s, _ in sp.train], args.stride, args.cache)
    held = poses(policy, args.data, [s for s, _ in sp.val], args.stride, args.cache)
    test = poses(policy, args.test, test_sessions, 1, args.cache)
    fits = {"none": None, "affine pose": affine_pose(train), "bearing gain": fit_control(train, True),
            "affine control": fit_control(train, False)}
    print(f"{args.policy}: fitted on {len(train['est'])} frames of {len(sp.train)} users of {args.data}; "
          f"A1 R² {' / '.join(CONTROL_FIELDS)}")
    print(f"| map | held-out users ({len(sp.val)}) | test users ({len(test_sessions)}) |")
    print("| --- | --- | --- |")
    figures = {"fitted_on_frames_count": len(train["est"]), "held_out_users_r2": {}, "test_users_r2": {}}
    for name, W in fits.items():
        held_r2, test_r2 = a1_r2(held, W), a1_r2(test, W)
        figures["held_out_users_r2"][name] = dict(zip(CONTROL_FIELDS, map(float, held_r2)))
        figures["test_users_r2"][name] = dict(zip(CONTROL_FIELDS, map(float, test_r2)))
        print(f"| {name} | {' / '.join(f'{v:.3f}' for v in held_r2)} | {' / '.join(f'{v:.3f}' for v in test_r2)} |")
    for name, W in fits.items():
        if W is not None:
            print(f"{name}:\n{np.array2string(W, precision=3, suppress_small=True)}")
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
