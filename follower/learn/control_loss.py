"""Controller C in torch, so that M1 can be trained on what A1 will do with its pose (not the paper's).

`control` is follower.core.controller.control with the same defaults, differentiable almost everywhere
(the clips pass no gradient where they bind, as a saturated command does not change). It is checked
against the numpy original in tests/test_control_loss.py; the daemon flies the original.
"""

from __future__ import annotations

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
