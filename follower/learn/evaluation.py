"""Offline evaluation: R² and RMSE per control variable, for each policy and the mean predictor.

Policies are loaded and run exactly as the daemon runs them (follower.policy.registry.load_policy:
manifest checks, ONNX Runtime sessions, A1's controller C), so what is measured is what flies:

    A1 = C(M1(image), odom)      A2 = M2(image, odom)      A3 = M3(M1(image), odom)

against the labels C(true pose, true velocity). The mean predictor answers every frame with the mean
label of the training sessions (so its R² on the test sessions is close to, not exactly, 0).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from follower.core.jsonable import to_json
from follower.core.types import CONTROL_FIELDS, POSE_FIELDS
from follower.learn import metrics as M
from follower.dataset import Dataset, split

# R² on the authors' real test set with 50k training frames (the paper, Table/Fig. of R² vs size).
PAPER_R2 = {"ax": 0.59, "ay": 0.57, "vz": 0.82, "wz": 0.88}


@dataclass
class Evaluation:
    frames: int
    sessions: list[str]
    r2: dict[str, dict[str, float]] = field(default_factory=dict)  # approach -> variable -> R²
    rmse: dict[str, dict[str, float]] = field(default_factory=dict)
    pose_r2: dict[str, dict[str, float]] = field(default_factory=dict)  # approach -> pose field -> R² (theta wrap-aware)
    # Per session (one simulated user each): approach -> session -> variable -> R²; the spread over users.
    per_session: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    pose_per_session: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    policies: dict[str, str] = field(default_factory=dict)  # approach -> policy folder


def _rows(ds: Dataset, sessions: list[str], stride: int = 1):
    """Yield (session, image, odom, pose, control) in chunks, so a large test set never sits in memory
    twice; every `stride`-th frame only, when asked."""
    chunk = 2048 * stride
    for s in sessions:
        n = ds.session_length(s)
        for start in range(0, n, chunk):
            rows = slice(start, min(n, start + chunk), stride)
            yield s, ds.read(s, "image", rows), ds.read(s, "odom", rows), ds.read(s, "pose", rows), ds.read(s, "control", rows)


def evaluate(data: str | Path, policy_dirs: list[str | Path], *, split_name: str = "test", max_frames: int | None = None,
             progress: bool = True, where: Callable[[Dataset, str], np.ndarray] | None = None) -> Evaluation:
    """Evaluate the policies in `policy_dirs` on the test sessions (or "all"); `max_frames` evaluates an
    evenly spaced subset (a quick look; the model cards use every frame). `where(ds, session)` picks the
    frames that are scored (a boolean per frame of the session): the policies still see every frame, in
    order, as in flight, since their state (the view head's memory) depends on what came before."""
    from tqdm import tqdm

    from follower.policy.registry import load_policy

    policies = [load_policy(p) for p in policy_dirs]
    seen: dict[str, str] = {}
    for folder, p in zip(policy_dirs, policies):  # results are kept per approach
        if p.manifest.approach in seen:
            raise ValueError(f"{folder} and {seen[p.manifest.approach]} are both {p.manifest.approach}: "
                             "give one policy per approach (run the command again for the other)")
        seen[p.manifest.approach] = str(folder)
    with Dataset(data) as ds:
        if split_name == "all":
            sessions = ds.sessions
            train_mean = None
        else:
            sessions = ds.test_sessions()
            if not sessions:
                raise ValueError(f"{ds.path}: names no test sessions; use --split all to evaluate every session")
            sp = split(ds)
            train_mean = _mean_label(ds, [s for s, _ in sp.train])
        total = sum(ds.session_length(s) for s in sessions)
        stride = max(1, -(-total // max_frames)) if max_frames else 1
        labels, poses, preds = [], [], {p.manifest.approach: [] for p in policies}
        est = {p.manifest.approach: [] for p in policies}
        bar = tqdm(total=-(-total // stride) * len(policies), desc="evaluate", unit="frame", disable=not progress)
        owner = []  # the session of every evaluated row
        keep = []  # whether each row is scored (`where`)
        for session, image, odom, pose, control in _rows(ds, sessions, stride):
            if not owner or owner[-1] != session:  # a new user: a policy's memory of the last one goes
                for p in policies:
                    p.reset()
                picked = np.ones(ds.session_length(session), bool) if where is None else np.asarray(where(ds, session), bool)
                offset = 0
            keep.append(picked[offset : offset + len(control) * stride : stride])
            offset += len(control) * stride
            owner += [session] * len(control)
            labels.append(control.astype(np.float64))
            poses.append(pose.astype(np.float64))
            for p in policies:
                for start in range(0, len(image), 256):
                    out = p.infer(image[start : start + 256], odom[start : start + 256])
                    preds[p.manifest.approach].append(out.control)
                    if out.pose is not None:
                        est[p.manifest.approach].append(out.pose)
                    bar.update(len(out.control))
        bar.close()
    keep = np.concatenate(keep)
    if not keep.any():
        raise ValueError(f"{data}: no frame is picked to score")
    y = np.concatenate(labels)[keep]
    true_pose = np.concatenate(poses)[keep]
    owner = np.asarray(owner)[keep]
    scored = [s for s in sessions if (owner == s).any()]
    result = Evaluation(frames=len(y), sessions=scored)
    for p in policies:
        a = p.manifest.approach
        u = np.concatenate(preds[a])[keep]
        result.r2[a] = M.per_variable(M.r2(y, u))
        result.rmse[a] = M.per_variable(M.rmse(y, u))
        if est[a]:
            result.pose_r2[a] = _pose_scores(true_pose, np.concatenate(est[a])[keep])
        result.policies[a] = str(p.folder)
    for a in result.policies:
        u = np.concatenate(preds[a])[keep]
        pose_est = np.concatenate(est[a])[keep] if est[a] else None
        result.per_session[a], pose_rows = {}, {}
        for s in scored:
            rows = owner == s
            result.per_session[a][s] = M.per_variable(M.r2(y[rows], u[rows]))
            if pose_est is not None:
                pose_rows[s] = _pose_scores(true_pose[rows], pose_est[rows])
        if pose_rows:
            result.pose_per_session[a] = pose_rows
    mean = train_mean if train_mean is not None else y.mean(axis=0)
    result.r2["mean"] = M.per_variable(M.r2(y, mean))
    result.rmse["mean"] = M.per_variable(M.rmse(y, mean))
    return result


def _pose_scores(true_pose: np.ndarray, est: np.ndarray) -> dict[str, float]:
    """R² of each pose field (theta wrap-aware) and of the range sqrt(x² + y²), what M1 finds hardest."""
    scores = M.per_variable(M.pose_r2(true_pose, est), POSE_FIELDS)
    scores["range"] = float(M.r2(np.hypot(true_pose[:, 0], true_pose[:, 1])[:, None], np.hypot(est[:, 0], est[:, 1])[:, None])[0])
    return scores


def _mean_label(ds: Dataset, sessions: list[str]) -> np.ndarray:
    total, n = np.zeros(4), 0
    for s in sessions:
        c = ds.read(s, "control").astype(np.float64)
        total += c.sum(axis=0)
        n += len(c)
    return total / max(n, 1)


def table(ev: Evaluation) -> str:
    """The r2.md table: R² (RMSE) per variable, the paper's figures last."""
    head = "| approach | " + " | ".join(CONTROL_FIELDS) + " |"
    lines = [f"R² (RMSE) on {ev.frames} frames of sessions {', '.join(ev.sessions)}, against controller C's labels.", "",
             head, "|" + " --- |" * (len(CONTROL_FIELDS) + 1)]
    for a in ev.r2:
        cells = [f"{ev.r2[a][v]:.3f} ({ev.rmse[a][v]:.3f})" for v in CONTROL_FIELDS]
        lines.append(f"| {a} | " + " | ".join(cells) + " |")
    lines.append("| paper (real data, 50k) | " + " | ".join(f"{PAPER_R2[v]:.2f}" for v in CONTROL_FIELDS) + " |")
    if len(ev.sessions) > 1 and ev.per_session:
        lines += ["", f"Spread over the {len(ev.sessions)} sessions (one user each): median R² [worst, best].", "",
                  head, "|" + " --- |" * (len(CONTROL_FIELDS) + 1)]
        for a, by_session in ev.per_session.items():
            lines.append(f"| {a} | " + " | ".join(spread(by_session, v) for v in CONTROL_FIELDS) + " |")
    if ev.pose_r2:
        lines += ["", "M1's head-pose estimate, R² per pose field (theta wrap-aware):", "",
                  "| approach | " + " | ".join(POSE_FIELDS) + " |", "|" + " --- |" * (len(POSE_FIELDS) + 1)]
        for a, r in ev.pose_r2.items():
            lines.append(f"| {a} | " + " | ".join(f"{r[f]:.3f}" for f in POSE_FIELDS) + " |")
        for a, by_session in ev.pose_per_session.items():
            if len(by_session) > 1:
                lines.append(f"| {a}, per user | " + " | ".join(spread(by_session, f) for f in POSE_FIELDS) + " |")
    return "\n".join(lines) + "\n"


def over_sessions(by_session: dict[str, dict[str, float]], how) -> dict[str, float]:
    """`how` (np.median, np.min, ...) of each variable's per-session figure: the spread over users."""
    fields = next(iter(by_session.values()), {})
    return {f: float(how([r[f] for r in by_session.values()])) for f in fields}


def spread(by_session: dict[str, dict[str, float]], var: str) -> str:
    """'median [min, max]' of one variable's R² over sessions."""
    v = np.array([r[var] for r in by_session.values()], dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return "n/a"
    return f"{np.median(v):.2f} [{v.min():.2f}, {v.max():.2f}]"


def plot(ev: Evaluation, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(ev.r2) + ["paper"]
    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=120)
    width = 0.8 / len(names)
    x = np.arange(len(CONTROL_FIELDS))
    for i, name in enumerate(names):
        values = [PAPER_R2[v] if name == "paper" else ev.r2[name][v] for v in CONTROL_FIELDS]
        ax.bar(x + (i - (len(names) - 1) / 2) * width, values, width, label=name,
               hatch="//" if name == "paper" else None, alpha=0.6 if name == "paper" else 1.0)
    ax.set_xticks(x, CONTROL_FIELDS)
    ax.set_ylabel("R²")
    ax.set_ylim(max(-1.0, min(-0.1, ax.get_ylim()[0])), 1.0)  # very negative R² is clipped; the table has it
    ax.axhline(0, color="black", lw=0.6)
    ax.legend(ncol=len(names), fontsize=7, loc="upper left")
    ax.set_title("R² per control variable (test sessions)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write(ev: Evaluation, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    # Strict JSON: an R² that does not exist (a label without variance) is null, not NaN.
    (out / "r2.json").write_text(to_json(ev.r2, indent=2) + "\n")
    (out / "r2-details.json").write_text(to_json(ev.__dict__, indent=2) + "\n")
    (out / "r2.md").write_text(table(ev))
    plot(ev, out / "r2.png")
