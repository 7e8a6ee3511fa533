"""The sweep's figures, in the paper's style (PNG):

- r2_vs_size.png: R² versus training size T, one panel per control variable, mean and spread (±1 std,
  and min-max as whiskers) over replicas for A1, A2, A3, log x axis (the paper's Figure 4);
- timeseries.png: 16 s of the test file's most aggressive stretch (frame_activity marks the
  activities), ground truth and the three approaches' outputs per variable (Figure 5, top);
- scatter.png: prediction versus truth per variable and approach on evenly spaced test frames;
- frames.png: frames of that stretch with the ground truth drawn on them (follower.sim.card.annotate)
  and the truth and the three outputs side by side (Figure 3).

Policies are run exactly as the daemon runs them (follower.policy.registry.load_policy).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from follower.core.types import CONTROL_FIELDS
from follower.experiments.sweep import load_results, summary

COLOURS = {"truth": "black", "A1": "tab:blue", "A2": "tab:orange", "A3": "tab:green"}
SEGMENT_S = 16.0
UNITS = {"ax": "m/s²", "ay": "m/s²", "vz": "m/s", "wz": "rad/s"}


class FigureError(Exception):
    """Figures that cannot be made: the message says why."""


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def r2_vs_size(results: list[dict], path: Path) -> Path:
    plt = _plt()
    s = summary(results)
    sizes = np.array(sorted(s))
    fig, axes = plt.subplots(1, 4, figsize=(12, 3.2), dpi=120, sharey=True)
    for ax, v in zip(axes, CONTROL_FIELDS):
        for a in ("A1", "A2", "A3"):
            have = [t for t in sizes if a in s[t]]
            if not have:
                continue
            st = [s[t][a][v] for t in have]
            mean, std = np.array([x["mean"] for x in st]), np.array([x["std"] for x in st])
            lo, hi = np.array([x["min"] for x in st]), np.array([x["max"] for x in st])
            ax.plot(have, mean, "o-", color=COLOURS[a], label=a, ms=3, lw=1.2)
            ax.fill_between(have, mean - std, mean + std, color=COLOURS[a], alpha=0.2, lw=0)
            ax.errorbar(have, mean, yerr=[mean - lo, hi - mean], fmt="none", ecolor=COLOURS[a], alpha=0.5, lw=0.6)
        ax.set_xscale("log")
        ax.axhline(0, color="grey", lw=0.6)
        ax.set_title(v, fontsize=10)
        ax.set_xlabel("training frames T")
        ax.grid(alpha=0.3, which="both")
        ax.set_ylim(max(-1.0, min(-0.1, ax.get_ylim()[0])), 1.0)  # very negative R² clipped; the table has it
    axes[0].set_ylabel("R² (test)")
    axes[0].legend(fontsize=8, loc="lower right")
    n = {t: s[t]["A1"]["ax"]["n"] for t in sizes if "A1" in s[t]}
    fig.suptitle("R² vs training-set size: mean, ±1 std (band), min-max (whiskers); replicas per T: "
                 + ", ".join(f"{t}:{k}" for t, k in n.items()), fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _aggressive(ds, session: str) -> np.ndarray | None:
    """Per frame of `session`: is its activity an aggressive one? None if the file does not say."""
    from follower.sim.person import AGGRESSIVE

    a = ds._file[session].attrs  # per-session attributes (Dataset.session() would read the images too)
    if "frame_activity" not in a or "activity_names" not in a:
        return None
    names = json.loads(a["activity_names"])
    return np.isin(np.asarray(a["frame_activity"]), [names.index(n) for n in AGGRESSIVE if n in names])


def aggressive_segment(ds, seconds: float = SEGMENT_S, seed: int = 0, fps: float = 30.0):
    """(session, rows, aggressive per row) of a `seconds` window with the largest share of aggressive
    frames; among windows within 5% of the best, `seed` picks one. A file without frame_activity
    (e.g. real bags) gives the first window of the first long enough session, aggressive None."""
    w = int(round(seconds * fps))
    candidates = []
    for s in ds.sessions:
        aggressive = _aggressive(ds, s)
        if aggressive is None or len(aggressive) < w:
            continue
        share = np.convolve(aggressive.astype(float), np.ones(w) / w, mode="valid")
        candidates += [(share[i], s, i) for i in range(0, len(share), max(1, w // 4))]
    if not candidates:
        s = max(ds.sessions, key=ds.session_length)
        return s, slice(0, min(w, ds.session_length(s))), None
    best = max(c[0] for c in candidates)
    near = [c for c in candidates if c[0] >= best - 0.05]
    _, s, start = near[np.random.default_rng(seed).integers(len(near))]
    return s, slice(start, start + w), _aggressive(ds, s)[start : start + w]


def _infer(policies, image, odom) -> dict[str, np.ndarray]:
    out = {}
    for p in policies:
        rows = [p.infer(image[i : i + 256], odom[i : i + 256]).control for i in range(0, len(image), 256)]
        out[p.manifest.approach] = np.concatenate(rows)
    return out


def timeseries(t, truth, preds, aggressive, path: Path, title: str) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(4, 1, figsize=(9, 7), dpi=110, sharex=True)
    t = t - t[0]
    for i, (ax, v) in enumerate(zip(axes, CONTROL_FIELDS)):
        if aggressive is not None:
            ax.fill_between(t, 0, 1, where=aggressive, transform=ax.get_xaxis_transform(), color="red", alpha=0.08, lw=0)
        ax.plot(t, truth[:, i], color=COLOURS["truth"], lw=1.6, label="ground truth")
        for a, u in preds.items():
            ax.plot(t, u[:, i], color=COLOURS.get(a), lw=0.9, label=a)
        ax.set_ylabel(f"{v} ({UNITS[v]})")
        ax.grid(alpha=0.3)
    axes[0].legend(ncol=4, fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time (s); shaded: aggressive activity")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def scatter(truth, preds, path: Path, title: str) -> Path:
    from follower.learn import metrics as M

    plt = _plt()
    fig, axes = plt.subplots(len(preds), 4, figsize=(11, 2.8 * len(preds)), dpi=100, squeeze=False)
    for r, (a, u) in enumerate(preds.items()):
        r2 = M.r2(truth, u)
        for c, v in enumerate(CONTROL_FIELDS):
            ax = axes[r, c]
            ax.scatter(truth[:, c], u[:, c], s=2, alpha=0.3, color=COLOURS.get(a), lw=0)
            lim = [min(truth[:, c].min(), u[:, c].min()), max(truth[:, c].max(), u[:, c].max())]
            ax.plot(lim, lim, color="black", lw=0.6)
            ax.set_title(f"{a} {v}: R² {r2[c]:.2f}", fontsize=8)
            ax.set_xlabel("truth", fontsize=7)
            ax.set_ylabel("prediction", fontsize=7)
            ax.tick_params(labelsize=6)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def frames(images, poses, truth, preds, path: Path, title: str) -> Path:
    from follower.sim.card import annotate

    plt = _plt()
    n = len(images)
    fig, axes = plt.subplots(n, 2, figsize=(8, 2.0 * n), dpi=110, gridspec_kw={"width_ratios": [1.6, 1]},
                             squeeze=False)
    names = ["truth", *preds]
    width = 0.8 / len(names)
    for k in range(n):
        axes[k, 0].imshow(annotate(images[k], poses[k], truth[k]))
        axes[k, 0].axis("off")
        ax = axes[k, 1]
        x = np.arange(4)
        for j, name in enumerate(names):
            values = truth[k] if name == "truth" else preds[name][k]
            ax.bar(x + (j - (len(names) - 1) / 2) * width, values, width, color=COLOURS.get(name), label=name)
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_xticks(x, CONTROL_FIELDS, fontsize=7)
        ax.tick_params(labelsize=6)
    axes[0, 1].legend(fontsize=6, ncol=2)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _sweep_policies(results_dir: Path) -> list[Path]:
    biggest = sorted(results_dir.glob("T*/r00/a1/policy.toml"))
    if not biggest:
        raise FigureError(f"{results_dir}: no exported replica-0 policies; give --policies A1 A2 A3")
    folder = biggest[-1].parent.parent
    return [folder / a for a in ("a1", "a2", "a3")]


def sweep_figures(results_dir, out, *, policies=None, test_data=None, seed: int = 0, scatter_frames: int = 3000,
                  n_frames: int = 4) -> list[Path]:
    """Every figure of the sweep in `results_dir` (see the module docstring), into `out`."""
    from follower.experiments.sweep import table_md
    from follower.dataset import Dataset, DatasetError
    from follower.policy.base import PolicyError
    from follower.policy.registry import load_policy

    results_dir, out = Path(results_dir), Path(out)
    results = load_results(results_dir)
    if not results:
        raise FigureError(f"{results_dir}: no finished replicas (T*/r*/result.json)")
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "sweep.md"]
    (out / "sweep.md").write_text(table_md(results))
    written.append(r2_vs_size(results, out / "r2_vs_size.png"))
    if test_data is None:
        record = results_dir / "sweep.json"
        test_data = json.loads(record.read_text())["identity"]["test_data"] if record.exists() else None
    if test_data is None:
        raise FigureError(f"{results_dir}: no sweep.json naming the test file; give --test-data")
    folders = policies or _sweep_policies(results_dir)
    try:
        loaded = [load_policy(p) for p in folders]
        for p in loaded:
            p.warm_up()
        with Dataset(test_data) as ds:
            s, rows, aggressive = aggressive_segment(ds, seed=seed)
            img, odom = ds.read(s, "image", rows), ds.read(s, "odom", rows)
            truth, pose, t = ds.read(s, "control", rows), ds.read(s, "pose", rows), ds.read(s, "t", rows)
            preds = _infer(loaded, img, odom)
            what = f"{s}, frames {rows.start}-{rows.stop}\npolicies {os.path.commonpath([str(f) for f in folders])}"
            kind = "the most aggressive 16 s" if aggressive is not None else "16 s (the file marks no activities)"
            written.append(timeseries(np.asarray(t, float), truth, preds, aggressive, out / "timeseries.png",
                                      f"{kind}: {what}"))
            pick = np.linspace(0, len(img) - 1, n_frames).astype(int)
            written.append(frames(img[pick], pose[pick], truth[pick], {k: v[pick] for k, v in preds.items()},
                                  out / "frames.png", f"{s}: frames {', '.join(str(rows.start + i) for i in pick)}"))
            # Scatter: evenly spaced frames of every session.
            total = sum(ds.session_length(x) for x in ds.sessions)
            stride = max(1, total // scatter_frames)
            ys, ps = [], {p.manifest.approach: [] for p in loaded}
            for x in ds.sessions:
                sl = slice(0, None, stride)
                ys.append(ds.read(x, "control", sl))
                for k, v in _infer(loaded, ds.read(x, "image", sl), ds.read(x, "odom", sl)).items():
                    ps[k].append(v)
            y = np.concatenate(ys).astype(np.float64)
            written.append(scatter(y, {k: np.concatenate(v) for k, v in ps.items()}, out / "scatter.png",
                                   f"prediction vs truth, {len(y)} test frames (every {stride}th) of {test_data}"))
    except (DatasetError, PolicyError, OSError, KeyError) as exc:
        raise FigureError(str(exc)) from None
    return written
