"""Pictures and numbers that describe a dataset: the preview contact sheet and the dataset card's figures.

`contact_sheet` draws frames enlarged, each with the head's projected position (circle of the
head's apparent size, from `core.camera.project`) and the control labels as arrows: a top-down arrow for
(ax, ay) from the frame's centre (forward = up, left = left), a vertical arrow at the right edge for
vz, a horizontal one at the top for wz (counter-clockwise = left). `make_card` writes histograms,
an examples sheet and a JSON of statistics for docs/dataset.md. Errors reading the file are
`DatasetError`s naming it.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from follower.core.camera import project
from follower.core.jsonable import to_json
from follower.core.types import CONTROL_FIELDS
from follower.dataset import Dataset, DatasetError
from follower.sim.state import projected_radius_px

SCALE = 3


def annotate(image: np.ndarray, pose, control, caption: str = "", scale: int = SCALE) -> np.ndarray:
    """One enlarged RGB frame with the head's projection and the label arrows."""
    img = cv2.resize(np.ascontiguousarray(image), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    h, w = img.shape[:2]
    pose = np.asarray(pose, dtype=np.float64)
    uv = project(pose[:3])
    if uv is not None:
        r = max(2, int(round(projected_radius_px(float(pose[0])) * scale)))
        c = (int(round(uv[0] * scale)), int(round(uv[1] * scale)))
        cv2.circle(img, c, r, (255, 255, 0), 1, cv2.LINE_AA)
        cv2.drawMarker(img, c, (255, 255, 0), cv2.MARKER_CROSS, 6, 1)
    ax, ay, vz, wz = (float(v) for v in control)
    k = 0.2 * h  # pixels per unit (m/s^2, m/s, rad/s)
    cx, cy = w // 2, h // 2
    green, orange, magenta = (60, 255, 60), (255, 160, 0), (255, 60, 255)
    cv2.arrowedLine(img, (cx, cy), (int(cx - ay * k), int(cy - ax * k)), green, 2, cv2.LINE_AA, tipLength=0.25)
    e = 3 * scale  # arrows for vz and wz run along the right and top edges
    cv2.arrowedLine(img, (w - e, cy), (w - e, int(cy - vz * k)), orange, 2, cv2.LINE_AA, tipLength=0.25)
    cv2.arrowedLine(img, (cx, e), (int(cx - wz * k), e), magenta, 2, cv2.LINE_AA, tipLength=0.25)
    if caption:
        fs = 0.12 * scale
        cv2.putText(img, caption, (3, h - 5), cv2.FONT_HERSHEY_SIMPLEX, fs, (0, 0, 0), 2, cv2.LINE_AA)
        cv2.putText(img, caption, (3, h - 5), cv2.FONT_HERSHEY_SIMPLEX, fs, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def grid(tiles: list[np.ndarray], columns: int) -> np.ndarray:
    h, w = tiles[0].shape[:2]
    rows = math.ceil(len(tiles) / columns)
    sheet = np.zeros((rows * h + (rows - 1) * 2, columns * w + (columns - 1) * 2, 3), dtype=np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, columns)
        sheet[r * (h + 2) : r * (h + 2) + h, c * (w + 2) : c * (w + 2) + w] = t
    return sheet


def _tile(ds: Dataset, session: str, index: int, caption: str, scale: int = SCALE) -> np.ndarray:
    image = ds.read(session, "image", index)
    pose = ds.read(session, "pose", index)
    control = ds.read(session, "control", index)
    return annotate(image, pose, control, caption, scale)


def contact_sheet(path, *, frames: int = 24, columns: int = 6, seed: int = 0) -> np.ndarray:
    """Frames spread over every session of the file at `path`, annotated, as one RGB image."""
    rng = np.random.default_rng(seed)
    with Dataset(path) as ds:
        names = ds.sessions
        tiles = []
        for i in range(max(1, frames)):
            s = names[i % len(names)]
            k = int(rng.integers(ds.session_length(s)))
            tiles.append(_tile(ds, s, k, f"{s[-2:]}:{k} d={_distance(ds, s, k):.1f}"))
    return grid(tiles, max(1, min(columns, len(tiles))))


def _distance(ds: Dataset, s: str, k: int) -> float:
    p = ds.read(s, "pose", k)
    return float(math.hypot(p[0], p[1]))


def save_png(path, rgb: np.ndarray) -> Path:
    path = Path(path)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise DatasetError(f"{path}: cannot write the image")
    return path


# --- the dataset card -----------------------------------------------------------------------------


def _load_labels(ds: Dataset) -> dict:
    out: dict = {
        "session": [], "pose": [], "control": [], "velocity": [], "odom": [],
        "lights": [], "artifact": [], "crowd": [], "crouch": [],
    }
    for s in ds.sessions:
        n = ds.session_length(s)
        a = ds._file[s].attrs
        out["session"].append(np.full(n, s, dtype=object))
        for key in ("pose", "control", "velocity", "odom"):
            out[key].append(ds.read(s, key))
        for key, attr in (
            ("lights", "frame_lights"), ("artifact", "frame_artifact"), ("crowd", "frame_crowd"), ("crouch", "frame_crouch"),
        ):
            out[key].append(np.asarray(a[attr]) if attr in a else np.zeros(n, dtype=np.uint8))
    return {k: np.concatenate(v) for k, v in out.items()}


def r2(y: np.ndarray, prediction: np.ndarray) -> np.ndarray:
    """Coefficient of determination per column, as the paper reports it."""
    ss_res = np.sum((y - prediction) ** 2, axis=0)
    ss_tot = np.sum((y - y.mean(axis=0)) ** 2, axis=0)
    return 1.0 - ss_res / np.maximum(ss_tot, 1e-12)


def statistics(ds: Dataset, L: dict | None = None) -> dict:
    L = L or _load_labels(ds)
    pose, ctrl = L["pose"], L["control"]
    dist = np.hypot(pose[:, 0], pose[:, 1])
    uv = project(pose[:, :3].astype(np.float64))
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 108) & (uv[:, 1] >= 0) & (uv[:, 1] < 60)
    test = set(ds.test_sessions())
    is_test = np.array([s in test for s in L["session"]])
    stats: dict = {
        "file": str(ds.path),
        "code_sha256": str(ds.attrs.get("code_sha256", "")),
        "seed": int(ds.attrs.get("seed", -1)),
        "sessions": len(ds.sessions),
        "frames": int(len(pose)),
        "test_sessions": sorted(test),
        "test_frames": int(is_test.sum()),
        "head_in_image": float(inside.mean()),
        "dark_frames": float(np.mean(L["lights"] & 16 > 0)),
        "artifact_frames": float(np.mean(L["artifact"] > 0)),
        "bystander_in_view_frames": float(np.mean(L["crowd"] > 0)),
        "odom_minus_velocity_mae": float(np.mean(np.abs(L["odom"] - L["velocity"]))),
        "headwear": {},
        "percentiles": {},
    }
    for s in ds.sessions:
        hw = str(ds._file[s].attrs.get("headwear", "?"))
        stats["headwear"][hw] = stats["headwear"].get(hw, 0) + 1
    columns = {"x": pose[:, 0], "y": pose[:, 1], "z": pose[:, 2], "theta": pose[:, 3], "distance": dist}
    columns.update({name: ctrl[:, i] for i, name in enumerate(CONTROL_FIELDS)})
    for name, v in columns.items():
        stats["percentiles"][name] = {
            "mean": float(np.mean(v)),
            "std": float(np.std(v)),
            **{f"p{q}": float(np.percentile(v, q)) for q in (1, 10, 50, 90, 99)},
        }
    stats["control_saturated"] = {
        name: float(np.mean(np.abs(ctrl[:, i]) >= lim - 1e-6)) for i, (name, lim) in enumerate(zip(CONTROL_FIELDS, (1.0, 1.0, np.inf, 2.0)))
    }
    if is_test.any() and (~is_test).any():
        train_mean = ctrl[~is_test].mean(axis=0)
        y = ctrl[is_test]
        stats["mean_predictor_r2_test"] = dict(zip(CONTROL_FIELDS, r2(y, np.broadcast_to(train_mean, y.shape)).tolist()))
        # What odometry alone explains (C depends on the velocity too): a linear fit, train -> test.
        # Whatever a model scores above this must come from the image.
        X = np.c_[L["odom"], np.ones(len(pose))].astype(np.float64)
        w, *_ = np.linalg.lstsq(X[~is_test], ctrl[~is_test].astype(np.float64), rcond=None)
        stats["odometry_linear_r2_test"] = dict(zip(CONTROL_FIELDS, r2(y, X[is_test] @ w).tolist()))
        # A ridge regression on coarse grey pixels plus odometry: the image helps even a linear model,
        # and how far below the paper's CNN it stays shows how much reading the image takes.
        F = np.concatenate([_coarse_pixels(ds, s) for s in ds.sessions])
        X = np.c_[F, L["odom"], np.ones(len(pose))]
        Y = ctrl.astype(np.float64)

        def fit(rows, lam):
            A = X[rows]
            return np.linalg.solve(A.T @ A + lam * np.eye(A.shape[1]), A.T @ Y[rows])

        # The ridge strength is chosen on two held-out training sessions, never on the test sessions.
        train_names = [s for s in ds.sessions if s not in test]
        held = np.isin(L["session"], train_names[-2:]) if len(train_names) > 2 else np.zeros(len(pose), bool)
        lam = 300.0
        if held.any():
            fit_rows = ~is_test & ~held
            scores = {c: float(np.mean(r2(Y[held], X[held] @ fit(fit_rows, c)))) for c in (30.0, 300.0, 3000.0, 30000.0)}
            lam = max(scores, key=scores.get)
        w = fit(~is_test, lam)
        stats["pixels_linear_ridge"] = lam
        stats["pixels_linear_r2_test"] = dict(zip(CONTROL_FIELDS, r2(y, X[is_test] @ w).tolist()))
    return stats


def _coarse_pixels(ds: Dataset, session: str, block: int = 4, chunk: int = 1024) -> np.ndarray:
    """Grey 15x27 thumbnails (block means), flattened and centred, read a chunk at a time."""
    n = ds.session_length(session)
    out = []
    for a in range(0, n, chunk):
        img = ds.read(session, "image", slice(a, min(n, a + chunk))).astype(np.float32).mean(axis=3) / 255.0
        m, h, w = img.shape
        out.append(img.reshape(m, h // block, block, w // block, block).mean(axis=(2, 4)).reshape(m, -1) - 0.5)
    return np.concatenate(out).astype(np.float64)


def histograms(L: dict, path) -> Path:
    try:
        import matplotlib
    except ImportError:  # pragma: no cover - depends on the install
        raise DatasetError(f"{path}: drawing histograms needs matplotlib: pip install 'follower[train]'") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pose, ctrl = L["pose"], L["control"]
    panels = [
        ("x (m)", pose[:, 0]),
        ("y (m)", pose[:, 1]),
        ("z (m)", pose[:, 2]),
        ("theta (rad)", pose[:, 3]),
        ("distance (m)", np.hypot(pose[:, 0], pose[:, 1])),
        ("head azimuth (rad)", np.arctan2(pose[:, 1], pose[:, 0])),
        ("ax (m/s²)", ctrl[:, 0]),
        ("ay (m/s²)", ctrl[:, 1]),
        ("vz (m/s)", ctrl[:, 2]),
        ("wz (rad/s)", ctrl[:, 3]),
        ("vx true (m/s)", L["velocity"][:, 0]),
        ("odom − true vx (m/s)", L["odom"][:, 0] - L["velocity"][:, 0]),
    ]
    fig, axes = plt.subplots(3, 4, figsize=(11, 6.5))
    for ax, (title, v) in zip(axes.ravel(), panels):
        lo, hi = np.percentile(v, [0.5, 99.5])
        ax.hist(np.clip(v, lo, hi), bins=60, color="#3b6ea8")
        ax.set_title(title, fontsize=9)
        ax.tick_params(labelsize=7)
        ax.set_yticks([])
    fig.suptitle(f"{len(pose)} frames", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)
    return Path(path)


def _pick(mask: np.ndarray, rng: np.random.Generator) -> int | None:
    idx = np.flatnonzero(mask)
    return int(rng.choice(idx)) if len(idx) else None


def examples(ds: Dataset, L: dict, path, seed: int = 0) -> Path:
    """A sheet of frames across lighting, headwear, distance, crowding and artifacts."""
    rng = np.random.default_rng(seed)
    pose, lights = L["pose"], L["lights"]
    dist = np.hypot(pose[:, 0], pose[:, 1])
    clean = L["artifact"] == 0
    ok = clean & (pose[:, 0] > 0.4)
    n_on = sum(((lights >> b) & 1) for b in range(4))
    dark = (lights & 16) > 0
    headwear = np.array([str(ds._file[s].attrs.get("headwear", "")) for s in L["session"]])
    wanted = [
        ("4 lights", ok & (n_on == 4) & ~dark),
        ("2 lights", ok & (n_on == 2) & ~dark),
        ("1 light", ok & (n_on == 1) & ~dark),
        ("dark spell", ok & dark),
        ("no headwear", ok & (headwear == "none") & ~dark),
        ("black cap", ok & (headwear == "cap") & ~dark),
        ("headband", ok & (headwear == "headband") & ~dark),
        ("turned away", ok & (np.abs(pose[:, 3]) > 2.2) & ~dark),
        ("near <1.1 m", ok & (dist < 1.1) & ~dark),
        ("1.5 m", ok & (np.abs(dist - 1.5) < 0.05) & ~dark),
        ("far >1.9 m", ok & (dist > 1.9) & ~dark),
        ("crouching", ok & (L["crouch"] > 50) & ~dark),
        ("bystander", ok & (L["crowd"] == 1) & ~dark),
        ("2+ bystanders", ok & (L["crowd"] >= 2) & ~dark),
        ("jpeg", L["artifact"] == 1),
        ("macroblocks", L["artifact"] == 2),
        ("frozen band", L["artifact"] == 3),
        ("head off-centre", ok & (np.abs(np.arctan2(pose[:, 1], pose[:, 0])) > 0.5) & ~dark),
    ]
    starts = {}
    offset = 0
    for s in ds.sessions:
        starts[s] = offset
        offset += ds.session_length(s)
    tiles = []
    for caption, mask in wanted:
        i = _pick(mask, rng)
        if i is None:
            continue
        s = L["session"][i]
        tiles.append(_tile(ds, s, i - starts[s], caption, scale=2))  # scale 2 keeps the committed PNG small
    if not tiles:
        raise DatasetError(f"{ds.path}: no frames to show")
    return save_png(path, grid(tiles, 6))


def make_card(path, out_dir) -> list[Path]:
    """Write img/dataset_hist.png, img/dataset_examples.png and img/dataset_stats.json under out_dir."""
    img = Path(out_dir) / "img"
    try:
        img.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DatasetError(f"{img}: cannot create: {exc.strerror or exc}") from None
    with Dataset(path) as ds:
        L = _load_labels(ds)
        stats = statistics(ds, L)
        written = [histograms(L, img / "dataset_hist.png"), examples(ds, L, img / "dataset_examples.png")]
    stats_path = img / "dataset_stats.json"
    stats_path.write_text(to_json(stats, indent=1) + "\n")
    written.append(stats_path)
    return written
