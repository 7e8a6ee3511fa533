"""Does averaging a policy with its mirror image help on people it never saw?

For every frame the policy also runs on the mirrored frame (image left-right, vy negated); its answer
is mirrored back (y, theta of the pose and ay, wz of the control negated) and averaged with the
plain answer. For the mediated approaches the poses are averaged (theta on the circle), then the
approach's controller (C for A1, M3 for A3) runs on the average; A2's controls are averaged.

Prints the pooled R² per variable, plain and averaged, and M1's pose R², on the sessions asked for.
Choose with it on validation users (never on the test set), e.g. the held-out sessions of a
training run; a policy exported with `--mirror-average` flies the averaged row. A diagnostic
(docs/learning.md cites its figures):

    python -m bench flip_average --policy policies/a1 --data data/fresh-240d.h5 --sessions-from runs/m1-ft240 [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bench import data_file, policy_folder, positive, run_folder, standalone
from follower.core.controller import control
from follower.core.mirror import average_poses, mirror, mirror_images
from follower.core.types import CONTROL_FIELDS, POSE_FIELDS
from follower.learn import metrics as M
from follower.dataset import Dataset, split
from follower.policy.registry import load_policy


ODOM_SIGN = mirror(np.ones(2), "odom").astype(np.float32)
KIND = "diagnostic"


def run(policy, images, odom):
    """(plain control, averaged control, plain pose, averaged pose) for a batch. Plain is the policy
    without mirror averaging (whatever its manifest says); averaged is what `mirror_average` flies."""
    mirrored = mirror_images(images).copy()
    if policy.manifest.approach == "A2":
        plain = policy.infer(images, odom).control
        um = mirror(policy.infer(mirrored, odom * ODOM_SIGN).control, "control")
        return plain, (plain + um) / 2, None, None
    m1 = policy.models["m1"]
    pose = m1.run(image=images)["pose"].astype(np.float64)
    pose_avg = average_poses(pose, mirror(m1.run(image=mirrored)["pose"].astype(np.float64), "pose"))

    def commands(p):
        if policy.manifest.approach == "A1":
            return control(p, odom.astype(np.float64), **policy.controller_params())
        return policy.models["m3"].run(pose=p.astype(np.float32), odom=odom)["control"].astype(np.float64)

    return commands(pose), commands(pose_avg), pose, pose_avg


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", type=policy_folder, required=True)
    ap.add_argument("--data", type=data_file, required=True)
    group = ap.add_mutually_exclusive_group(required=True)
    group.add_argument("--sessions-from", type=run_folder, help="a training run: its held-out validation users (its run.json)")
    group.add_argument("--all", action="store_true", help="every session of the file")
    ap.add_argument("--stride", type=positive(int), default=3, help="every N-th frame")
    args = ap.parse_args(argv)

    policy = load_policy(args.policy)
    with Dataset(args.data) as ds:
        if args.all:
            sessions = ds.sessions
        else:
            cfg = json.loads((Path(args.sessions_from) / "run.json").read_text())["config"]
            if cfg["val_mode"] != "sessions":
                raise SystemExit(f"{args.sessions_from} validated on frames, not on held-out users")
            held = split(ds, val_mode="sessions", val_sessions=cfg["val_sessions"], seed=cfg["split_seed"])
            sessions = [s for s, _ in held.val]
        rows: dict[str, list] = {k: [] for k in ("y", "u", "ua", "pose", "p", "pa")}
        for s in sessions:
            sl = slice(0, ds.session_length(s), args.stride)
            images, odom = ds.read(s, "image", sl), ds.read(s, "odom", sl).astype(np.float32)
            u, ua, p, pa = run(policy, images, odom)
            rows["y"].append(ds.read(s, "control", sl).astype(np.float64))
            rows["u"].append(u)
            rows["ua"].append(ua)
            if p is not None:
                rows["pose"].append(ds.read(s, "pose", sl).astype(np.float64))
                rows["p"].append(p)
                rows["pa"].append(pa)
    y = np.concatenate(rows["y"])
    figures: dict = {"sessions_count": len(sessions), "frames_count": len(y), "r2": {}}
    print(f"{args.policy} on {len(sessions)} sessions of {args.data}, {len(y)} frames (every {args.stride}th)")
    print("             " + " ".join(f"{k:>6s}" for k in CONTROL_FIELDS))
    for name, key in (("plain", "u"), ("averaged", "ua")):
        r2 = M.r2(y, np.concatenate(rows[key]))
        figures["r2"][name] = dict(zip(CONTROL_FIELDS, map(float, r2)))
        print(f"{name:10s} " + " ".join(f"{v:6.3f}" for v in r2))
    if rows["pose"]:
        truth = np.concatenate(rows["pose"])
        figures["pose_r2"] = {}
        print("pose       " + " ".join(f"{k:>6s}" for k in POSE_FIELDS))
        for name, key in (("plain", "p"), ("averaged", "pa")):
            r2 = M.pose_r2(truth, np.concatenate(rows[key]))
            figures["pose_r2"][name] = dict(zip(POSE_FIELDS, map(float, r2)))
            print(f"{name:10s} " + " ".join(f"{v:6.3f}" for v in r2))
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
