"""The Policy protocol every approach plugin implements.

A policy maps a preprocessed image (60, 108, 3) RGB uint8 and odometry (vx, vy) to a control
(ax, ay, vz, wz) in SI units, and exposes its intermediate outputs (the estimated head pose for the
mediated approaches) for the flight log. `infer` works on batches (evaluation, replay); `step` is the
single-frame call of the 30 Hz tick.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from follower.core.guard import clamp_range
from follower.core.mirror import mirror_averaged
from follower.core.types import IMAGE_SHAPE
from follower.policy.onnx import OnnxModel


class PolicyError(Exception):
    """A policy that cannot be loaded or does not match its manifest; the message names the file."""


@dataclass(frozen=True)
class Outputs:
    control: np.ndarray  # (N, 4) or (4,) for step()
    pose: np.ndarray | None = None  # the estimated head pose, for approaches that have one
    view: np.ndarray | None = None  # M1's view probabilities (follower.core.view), where M1 has them


class Policy:
    """Base class of approach plugins. Subclasses set `approach`, `roles` and implement `infer`."""

    approach: ClassVar[str]
    roles: ClassVar[tuple[str, ...]]  # the ONNX models it needs, by manifest role

    def __init__(self, name: str, folder: Path, manifest, models: dict[str, OnnxModel]):
        self.name = name
        self.folder = folder
        self.manifest = manifest
        self.models = models

    @classmethod
    def from_manifest(cls, folder: Path, manifest) -> "Policy":
        missing = [r for r in cls.roles if r not in manifest.models]
        if missing:
            raise PolicyError(f"{folder / 'policy.toml'}: approach {cls.approach} needs models {missing}")
        models = {role: OnnxModel(manifest.path(role)) for role in cls.roles}  # loaded from `folder`
        return cls(manifest.name, folder, manifest, models)

    def estimate_head(self, images: np.ndarray) -> dict[str, np.ndarray]:
        """M1's outputs for a batch of frames, float64: "pose" (N, 4) and, where M1 has a view head,
        "view" (N, 3). With the manifest's `mirror_average`, M1 also sees each frame mirrored, in the
        same run, and the two estimates are averaged."""
        def m1(frames):
            return self.models["m1"].run(image=frames)

        if not self.manifest.mirror_average:
            return {k: v.astype(np.float64) for k, v in m1(images).items()}
        return mirror_averaged(m1, images)

    def guarded_pose(self, pose: np.ndarray) -> np.ndarray:
        """M1's pose as the approach acts on it: its range within the manifest's [range_guard], where
        there is one (follower.core.guard)."""
        guard = self.manifest.range_guard
        return pose if guard is None else clamp_range(pose, guard.min_m, guard.max_m)[0]

    def controller_params(self) -> dict | None:
        """The parameters of the hand-designed controller C this policy runs, or None if it has none."""
        return None

    def configure_controller(self, params: dict) -> None:
        """Use these controller C parameters from now on (the console's `set controller.*`). A policy
        without controller C ignores them."""

    def infer(self, images: np.ndarray, odom: np.ndarray) -> Outputs:  # pragma: no cover - abstract
        """Frames in time order (a policy may remember what it saw, until `reset`)."""
        raise NotImplementedError

    def reset(self) -> None:
        """Forget what earlier frames showed: a new flight, or this policy engaged again."""

    def step(self, image: np.ndarray, odom) -> Outputs:
        """One frame: image (60, 108, 3) uint8 RGB, odom (2,) -> control (4,) and pose (4,) or None."""
        if image.shape != IMAGE_SHAPE or image.dtype != np.uint8:
            raise ValueError(f"policy {self.name}: image must be {IMAGE_SHAPE} uint8, got {image.shape} {image.dtype}")
        out = self.infer(image[None], np.asarray(odom, dtype=np.float32).reshape(1, 2))
        return Outputs(*(None if a is None else a[0] for a in (out.control, out.pose, out.view)))

    def warm_up(self, steps: int = 5, timeout: float | None = None) -> None:
        """Run a few frames so that the first real tick pays no allocation or graph set-up cost.

        With `timeout` (seconds), a warm-up still running then is cancelled (OnnxModel.cancel) and the
        policy refused with PolicyError: a graph can loop for ever (an ONNX Loop of 2^62 iterations),
        and the daemon must neither hang at start nor fly it."""
        frame = np.full(IMAGE_SHAPE, 128, dtype=np.uint8)

        def steps_then_reset():
            for _ in range(steps):
                self.step(frame, (0.0, 0.0))
            self.reset()

        if timeout is None:
            steps_then_reset()
            return
        failure: list[BaseException] = []

        def worker():
            try:
                steps_then_reset()
            except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
                failure.append(exc)

        thread = threading.Thread(target=worker, name=f"warm-up {self.name}", daemon=True)
        thread.start()
        thread.join(timeout)
        if thread.is_alive():
            for model in self.models.values():
                model.cancel()
            thread.join(5.0)  # a cancelled run ends at its next node; daemon=True if it does not
            raise PolicyError(f"policy {self.name} ({self.folder}): warm-up did not finish within {timeout:g} s "
                              "(policies.warmup_timeout_s); refused")
        if failure:
            raise failure[0]

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} from {self.folder}>"
