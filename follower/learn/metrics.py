"""Regression metrics of the paper: coefficient of determination R² and RMSE, per variable.

R² = 1 - sum((y - y_hat)^2) / sum((y - mean(y))^2), per column, with mean(y) taken over the evaluated
set itself: a perfect prediction scores 1, predicting the evaluated set's mean scores 0, and a worse
predictor scores below 0 (no lower bound). A column with no variance has no R² (NaN).
"""

from __future__ import annotations

import numpy as np

from follower.core.types import CONTROL_FIELDS, wrap_angle


def _pair(y_true, y_pred) -> tuple[np.ndarray, np.ndarray]:
    y_true = np.asarray(y_true, dtype=np.float64)
    y_pred = np.asarray(y_pred, dtype=np.float64)
    if y_true.ndim == 1:  # one variable: y_pred is per sample (N,) or a scalar
        y_true = y_true[:, None]
        y_pred = y_pred.reshape(-1, 1) if y_pred.ndim else y_pred
    # (N, K) y_true: y_pred is (N, K) or one constant row (K,)
    y_pred = np.broadcast_to(y_pred, y_true.shape)
    if len(y_true) == 0:
        raise ValueError("no samples")
    return y_true, y_pred


def r2(y_true, y_pred) -> np.ndarray:
    """R² per column of (N, K) arrays (or (N,) -> shape (1,)); y_pred may be a (K,) constant."""
    y_true, y_pred = _pair(y_true, y_pred)
    ss_res = ((y_true - y_pred) ** 2).sum(axis=0)
    ss_tot = ((y_true - y_true.mean(axis=0)) ** 2).sum(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ss_tot > 0, 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0), np.nan)


def r2_angle(y_true, y_pred) -> np.ndarray:
    """R² of angles (rad), wrap-aware: residuals are wrapped to [-pi, pi), and the spread is taken about
    the circular mean, so predicting pi - 0.01 for -pi + 0.01 is a small error, not a large one."""
    y_true, y_pred = _pair(y_true, y_pred)
    centre = np.arctan2(np.sin(y_true).mean(axis=0), np.cos(y_true).mean(axis=0))
    ss_res = (wrap_angle(y_true - y_pred) ** 2).sum(axis=0)
    ss_tot = (wrap_angle(y_true - centre) ** 2).sum(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ss_tot > 0, 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0), np.nan)


def pose_r2(pose_true, pose_pred) -> np.ndarray:
    """R² per pose field (x, y, z, theta), theta wrap-aware."""
    out = r2(np.asarray(pose_true)[:, :3], np.asarray(pose_pred)[:, :3])
    return np.concatenate([out, r2_angle(np.asarray(pose_true)[:, 3], np.asarray(pose_pred)[:, 3])])


def rmse(y_true, y_pred) -> np.ndarray:
    y_true, y_pred = _pair(y_true, y_pred)
    return np.sqrt(((y_true - y_pred) ** 2).mean(axis=0))


def per_variable(values: np.ndarray, fields=CONTROL_FIELDS) -> dict[str, float]:
    values = np.asarray(values).reshape(-1)
    if len(values) != len(fields):
        raise ValueError(f"{len(values)} values for {len(fields)} fields {tuple(fields)}")
    return {f: float(v) for f, v in zip(fields, values)}
