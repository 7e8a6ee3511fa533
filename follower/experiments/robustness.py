"""Robustness sets: the conditions the standard unseen-user test set does not show, each a file made from
a seed of its own that no training or selection uses (follower.dataset.ROBUSTNESS_SEEDS):

    follower experiments robustness make --dir data
    follower experiments robustness evaluate --dir data --baseline-data data/broad-100.h5 \\
        --policies policies/a1 policies/a2 policies/a3 --out runs/robustness

- far: the user 2.0-3.5 m away (the standard set: 1-2 m);
- crowd: three bystanders, who start behind the user; scored on the frames with two or more of their
  heads in view;
- dark: dark spells every 12 s on average, 3-8 s long, with 1-3 % of the light left (the standard set:
  one every 50 s, 1-4 s, 4 %);
- look-away: the drone turns 60-180 degrees away from the user six times a minute, for 1.5-4 s.

Each set is reported beside the standard set, per approach: the pooled R², the median and the worst
user, M1's pose R² (its range among them), and a linear fit on odometry alone (fitted on a training
file), which says how much of an R² the image has to earn.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from follower.core.jsonable import to_json
from follower.core.types import CONTROL_FIELDS
from follower.dataset import ROBUSTNESS_SEEDS, TEST_SEED, Dataset, held_out
from follower.files import write_text_atomic
from follower.learn import metrics as M
from follower.learn.evaluation import PAPER_R2, Evaluation, evaluate, over_sessions
from follower.sim.acquire import AcquireConfig
from follower.sim.world import Conditions

USERS, MINUTES = 12, 1.0
STANDARD = "standard"


def _crowd_in_view(ds: Dataset, session: str) -> np.ndarray:
    return np.asarray(ds.session_attrs(session)["frame_crowd"]) >= 2


@dataclass(frozen=True)
class RobustnessSet:
    name: str
    config: AcquireConfig
    scored: str  # which frames are scored, in words
    crowd_only: bool = False  # score only the frames with two or more bystanders' heads in view

    @property
    def file(self) -> str:
        return f"robust-{self.name}.h5"

    def where(self):
        return _crowd_in_view if self.crowd_only else None


def _config(name: str, **kw) -> AcquireConfig:
    return AcquireConfig(users=USERS, minutes=MINUTES, seed=ROBUSTNESS_SEEDS[name], test_sessions=0, **kw)


SETS = (
    RobustnessSet("far", _config("far", standoff=(2.0, 3.5)), "every frame"),
    RobustnessSet("crowd", _config("crowd", conditions=Conditions(bystanders=(3, 3), crowd_behind=1.0)),
                  "frames with 2+ bystanders' heads in view", crowd_only=True),
    RobustnessSet("dark", _config("dark", conditions=Conditions(dark_gap_s=12.0, dark_seconds=(3.0, 8.0),
                                                                dark_level=(0.01, 0.03))), "every frame"),
    RobustnessSet("look-away", _config("look-away", look_away=6.0), "every frame"),
)
BY_NAME = {s.name: s for s in SETS}
STANDARD_FILE = "test-users.h5"


def make(folder: str | Path, names: list[str] | None = None, workers: int = 2, progress: bool = True,
         users: int = USERS, minutes: float = MINUTES) -> list[Path]:
    """Acquire the robustness sets that `folder` does not hold yet; returns every set's path. `users` and
    `minutes` other than the defaults make smaller sets of the same people (for tests)."""
    from follower.sim.acquire import acquire

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in SETS if names is None else [BY_NAME[n] for n in names]:
        path = folder / s.file
        if not path.exists():
            acquire(path, replace(s.config, users=users, minutes=minutes), workers=workers, show_progress=progress)
        paths.append(path)
    return paths


def check_set(path: Path, name: str) -> None:
    """Refuse a file that is not the set it is named for (another seed, another generator)."""
    with Dataset(path) as ds:
        what = held_out(ds.attrs)
        seed = TEST_SEED if name == STANDARD else ROBUSTNESS_SEEDS[name]
        if what is None or int(ds.attrs.get("seed", -1)) != seed:
            raise ValueError(f"{path}: not the {name} set (seed {seed}); make it with `follower experiments "
                             "robustness make`" + (" or the standard test set's command" if name == STANDARD else ""))


def odometry_fit(baseline_data: str | Path) -> np.ndarray:
    """Least-squares weights of control ~ (vx, vy, 1) over every session of a training file."""
    with Dataset(baseline_data) as ds:
        if held_out(ds.attrs):
            raise ValueError(f"{baseline_data} is {held_out(ds.attrs)}: the baseline is fitted on training data")
        X = np.concatenate([ds.read(s, "odom") for s in ds.sessions]).astype(np.float64)
        Y = np.concatenate([ds.read(s, "control") for s in ds.sessions]).astype(np.float64)
    w, *_ = np.linalg.lstsq(np.c_[X, np.ones(len(X))], Y, rcond=None)
    return w


def odometry_r2(path: Path, weights: np.ndarray, where=None) -> dict[str, float]:
    """The odometry-only linear fit's R² on the scored frames of `path`."""
    with Dataset(path) as ds:
        rows = [(ds.read(s, "odom"), ds.read(s, "control"), None if where is None else where(ds, s)) for s in ds.sessions]
    X = np.concatenate([o if k is None else o[k] for o, _, k in rows]).astype(np.float64)
    Y = np.concatenate([c if k is None else c[k] for _, c, k in rows]).astype(np.float64)
    return M.per_variable(M.r2(Y, np.c_[X, np.ones(len(X))] @ weights))


def _summary(ev: Evaluation) -> dict:
    out = {}
    for a, per in ev.per_session.items():
        out[a] = {
            "r2": ev.r2[a],
            "median": over_sessions(per, np.median),
            "worst": over_sessions(per, np.min),
            "pose_r2": ev.pose_r2.get(a, {}),
        }
    return out


def evaluate_sets(folder: str | Path, policies: list[str | Path], baseline_data: str | Path, names: list[str] | None = None,
                  progress: bool = True) -> dict:
    """Every policy on the standard set and each robustness set; the odometry baseline beside each."""
    folder = Path(folder)
    weights = odometry_fit(baseline_data)
    chosen = [STANDARD] + [s.name for s in SETS] if names is None else names
    results = {"baseline_data": str(baseline_data), "policies": [str(p) for p in policies], "sets": {}}
    for name in chosen:
        s = BY_NAME.get(name)
        path = folder / (STANDARD_FILE if s is None else s.file)
        check_set(path, name)
        where = None if s is None else s.where()
        ev = evaluate(path, policies, split_name="all", where=where, progress=progress)
        results["sets"][name] = {
            "file": str(path), "frames": ev.frames, "users": len(ev.sessions),
            "scored": "every frame" if s is None else s.scored,
            "approaches": _summary(ev), "odometry_linear": odometry_r2(path, weights, where),
        }
    return results


def table(results: dict) -> str:
    """robustness.md: per set, per approach: pooled R² (median, worst user); the odometry fit; the paper."""
    head = "| set | approach | " + " | ".join(CONTROL_FIELDS) + " | M1 range / theta |"
    lines = ["Pooled R² per control variable (the median and the worst user in brackets); the odometry-only "
             "linear fit beside each set; every set scored against controller C's labels.", "",
             head, "|" + " --- |" * (len(CONTROL_FIELDS) + 3)]
    for name, r in results["sets"].items():
        label = f"{name} ({r['users']} users, {r['frames']} frames: {r['scored']})"
        for a, x in r["approaches"].items():
            cells = [f"{x['r2'][v]:.2f} ({x['median'][v]:.2f}, {x['worst'][v]:.2f})" for v in CONTROL_FIELDS]
            pose = x["pose_r2"]
            pose_cell = f"{pose['range']:.2f} / {pose['theta']:.2f}" if pose else ""
            lines.append(f"| {label} | {a} | " + " | ".join(cells) + f" | {pose_cell} |")
            label = ""
        lines.append("| | odometry alone | " + " | ".join(f"{r['odometry_linear'][v]:.2f}" for v in CONTROL_FIELDS) + " | |")
    lines.append("| | paper (real data, 50k) | " + " | ".join(f"{PAPER_R2[v]:.2f}" for v in CONTROL_FIELDS) + " | |")
    return "\n".join(lines) + "\n"


def below_paper(results: dict) -> list[str]:
    """Every (set, approach, variable) whose pooled R² is below the paper's."""
    return [f"{name} {a} {v} {x['r2'][v]:.2f} < {PAPER_R2[v]:.2f}"
            for name, r in results["sets"].items() for a, x in r["approaches"].items()
            for v in CONTROL_FIELDS if x["r2"][v] < PAPER_R2[v]]


def plot(results: dict, path: Path) -> None:
    """One panel per control variable: R² per set, a bar per approach, the paper's figure as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = list(results["sets"])
    approaches = sorted({a for r in results["sets"].values() for a in r["approaches"]})
    fig, axes = plt.subplots(1, len(CONTROL_FIELDS), figsize=(4 * len(CONTROL_FIELDS), 3.6), sharey=True)
    width = 0.8 / (len(approaches) + 1)
    for ax, v in zip(axes, CONTROL_FIELDS):
        x = np.arange(len(sets))
        for k, a in enumerate(approaches):
            ax.bar(x + k * width, [results["sets"][s]["approaches"].get(a, {}).get("r2", {}).get(v, np.nan) for s in sets],
                   width, label=a)
        ax.bar(x + len(approaches) * width, [results["sets"][s]["odometry_linear"][v] for s in sets], width,
               color="0.7", label="odometry alone")
        ax.axhline(PAPER_R2[v], color="k", ls="--", lw=1, label="paper")
        ax.set_xticks(x + width * len(approaches) / 2, sets, rotation=30)
        ax.set_title(v)
    values = ([x["r2"][v] for r in results["sets"].values() for x in r["approaches"].values() for v in CONTROL_FIELDS]
              + [r["odometry_linear"][v] for r in results["sets"].values() for v in CONTROL_FIELDS])
    lowest = min((v for v in values if v is not None and np.isfinite(v)), default=0.0)
    axes[0].set_ylim(min(-0.5, lowest - 0.1), 1.0)  # shared: every bar whole, however far below zero
    axes[0].set_ylabel("R²")
    axes[-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(results: dict, out: str | Path) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "robustness.json", to_json(results, indent=1) + "\n")
    write_text_atomic(out / "robustness.md", table(results))
    plot(results, out / "robustness.png")

