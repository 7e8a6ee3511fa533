"""The in-process simulated world as the daemon's camera and link (`kind = "sim"` for both)."""

from __future__ import annotations

import numpy as np

from follower.links.sim import SimLink
from follower.sim.flight import SimFlight
from follower.sim.person import sample_look
from follower.video.sim import SimCamera


def simulated_world(seed: int, clock, renderer=None):
    """A SimFlight with a scripted user, and the camera and link that fly it (on `clock`)."""
    from follower.sim.render import Renderer  # MuJoCo: imported only when a world is built

    look = sample_look(np.random.default_rng(seed), headwear="none")
    flight = SimFlight(renderer or Renderer(), look, seed=seed)
    return flight, SimCamera(flight, clock), SimLink(flight, clock)
