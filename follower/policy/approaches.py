"""The paper's three approaches as policy plugins (registered as entry points a1, a2, a3)."""

from __future__ import annotations

import numpy as np

from follower.core.controller import W_MAX, control
from follower.core.mirror import mirror_averaged_control
from follower.core.view import LastSeenSide, toward_unseen_head
from follower.policy.base import Outputs, Policy


class A1(Policy):
    """Mediated: M1 estimates the head pose, the hand-designed controller C turns it into a control."""

    approach = "A1"
    roles = ("m1",)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # Controller C's parameters: the manifest's (what offline evaluation uses too), changed live by
        # the daemon's config or the console's `set`.
        manifest_params = self.manifest.controller
        self._controller: dict = manifest_params.model_dump() if manifest_params is not None else {}
        view = self.manifest.view
        self._seen = LastSeenSide(view.seen_confidence, view.seen_bearing_deg) if view is not None else None

    def controller_params(self) -> dict:
        return dict(self._controller)

    def configure_controller(self, params: dict) -> None:
        self._controller = dict(params)

    def reset(self) -> None:
        if self._seen is not None:
            self._seen.reset()

    def infer(self, images, odom) -> Outputs:
        head = self.estimate_head(images)
        u = control(self.guarded_pose(head["pose"]), np.asarray(odom, dtype=np.float64), **self._controller)
        view = head.get("view")
        if view is not None and self._seen is not None:  # turn towards a head out of view
            rate = min(self.manifest.view.turn_rate, self._controller.get("w_max", W_MAX))
            u = toward_unseen_head(u, view, self._seen.update(view, head["pose"]), rate=rate,
                                   ax_scale=self.manifest.view.ax_scale)
        return Outputs(u, head["pose"], view)


class A2(Policy):
    """End-to-end: M2 maps image and odometry straight to a control."""

    approach = "A2"
    roles = ("m2",)

    def infer(self, images, odom) -> Outputs:
        def m2(frames, odometry):
            return self.models["m2"].run(image=frames, odom=odometry)["control"]

        if self.manifest.mirror_average:  # M2 also on the mirrored frame and odometry, controls averaged
            return Outputs(mirror_averaged_control(m2, images, odom))
        return Outputs(m2(images, odom).astype(np.float64))


class A3(Policy):
    """Mediated with a learned controller: M1 estimates the pose, the MLP M3 replaces controller C."""

    approach = "A3"
    roles = ("m1", "m3")

    def infer(self, images, odom) -> Outputs:
        pose = self.estimate_head(images)["pose"]  # M3 learnt from poses alone: a view head goes unused
        u = self.models["m3"].run(pose=self.guarded_pose(pose), odom=odom)["control"]
        return Outputs(u.astype(np.float64), pose)
