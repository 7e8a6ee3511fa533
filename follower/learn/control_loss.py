"""Controller C in torch, so that M1 can be trained on what A1 will do with its pose (not the paper's).

`control` is follower.core.controller.control with the same defaults, differentiable almost everywhere
(the clips pass no gradient where they bind, as a saturated command does not change). It is checked
against the numpy original in tests/test_control_loss.py; the daemon flies the original.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from follower.core import controller as C


def control(pose: torch.Tensor, odom: torch.Tensor) -> torch.Tensor:
    """(N, 4) pose (x, y, z, theta) and (N, 2) velocity -> (N, 4) control (ax, ay, vz, wz), SI units."""
    x, y, z, theta = pose.float().unbind(-1)
    vx, vy = odom.float().unbind(-1)
    dvx = (x - C.DISTANCE * torch.cos(theta) - C.DELAY * vx) / C.ETA
    dvy = (y - C.DISTANCE * torch.sin(theta) - C.DELAY * vy) / C.ETA
    speed = torch.sqrt(dvx**2 + dvy**2 + 1e-12)  # the epsilon keeps the gradient finite at rest
    scale = torch.where(speed > C.V_MAX, C.V_MAX / speed, torch.ones_like(speed))
    ax = torch.clamp((dvx * scale - vx) / C.TAU, -C.A_MAX, C.A_MAX)
    ay = torch.clamp((dvy * scale - vy) / C.TAU, -C.A_MAX, C.A_MAX)
    wz = torch.clamp(torch.atan2(y, x) / C.TAU, -C.W_MAX, C.W_MAX)
    return torch.stack([ax, ay, z / C.ETA, wz], dim=-1)


def control_errors(pose: torch.Tensor, odom: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-sample absolute errors (N, 4) of controller C fed with `pose` against the control labels."""
    return (control(pose, odom) - target.float()).abs()


ERRORS = ("abs", "r2")


@dataclass(frozen=True)
class ControlLoss:
    """Per-sample control loss: `weights` (4,) times the absolute errors, or their squares ("r2")."""

    weights: torch.Tensor
    squared: bool

    def __call__(self, pose: torch.Tensor, odom: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        e = control_errors(pose, odom, target)
        return (e.square() if self.squared else e) @ self.weights


def make_control_loss(weight: float, error: str, labels: torch.Tensor) -> ControlLoss:
    """`weight` times the summed absolute errors ("abs", in SI units like the pose loss), or times the
    squared errors over each command's variance in `labels` (the training labels), whose mean is the sum
    over the four commands of 1 - R², the figure A1 is judged by ("r2")."""
    if error not in ERRORS:
        raise ValueError(f"control error must be one of {ERRORS}, got {error!r}")
    if error == "abs":
        return ControlLoss(torch.full((4,), float(weight)), squared=False)
    var = labels.double().var(dim=0, correction=0).clamp_min(1e-6)
    return ControlLoss((weight / var).float(), squared=True)
