"""A policy with privileged information: controller C on the simulator's true head pose.

Not an approach of the paper, and not loadable from a manifest: it is the reference the closed-loop
experiments compare A1/A2/A3 with (what A1 would do with a perfect M1), and a working policy for tests
of the tick that must not depend on trained models.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from follower.core.controller import control
from follower.policy.base import Outputs, Policy


class TruePosePolicy(Policy):
    approach = "C(true pose)"
    roles = ()

    def __init__(self, flight, name: str = "truth"):
        super().__init__(name, Path("."), None, {})
        self.flight = flight
        self._controller: dict = {}

    def controller_params(self) -> dict:
        return dict(self._controller)

    def configure_controller(self, params: dict) -> None:
        self._controller = dict(params)

    def infer(self, images, odom) -> Outputs:
        pose = np.repeat(self.flight.truth()[None], len(images), axis=0)
        return Outputs(control(pose, np.asarray(odom, dtype=np.float64), **self._controller), pose)
