"""Shared pieces for tests that fly the simulated world: a renderer-backed flight, its camera and link,
and policies implemented in Python (a privileged one that sees the true pose, and broken ones)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from follower.core.controller import control
from follower.daemon.clock import VirtualClock
from follower.links.sim import SimLink
from follower.policy.base import Outputs, Policy
from follower.sim.flight import SimFlight
from follower.sim.person import sample_look
from follower.video.sim import SimCamera


class TruePosePolicy(Policy):
    """Controller C on the simulator's true head pose: what A1 would do with a perfect M1."""

    approach = "TRUE"
    roles = ()

    def __init__(self, flight: SimFlight, name: str = "truth"):
        super().__init__(name, Path("."), None, {})
        self.flight = flight

    def infer(self, images, odom):
        pose = np.repeat(self.flight.truth()[None], len(images), axis=0)
        return Outputs(control(pose, odom), pose)


class NanPolicy(TruePosePolicy):
    def infer(self, images, odom):
        return Outputs(np.full((len(images), 4), np.nan))


class SlowPolicy(TruePosePolicy):
    def __init__(self, flight, seconds: float, name: str = "slow"):
        super().__init__(flight, name)
        self.seconds = seconds

    def infer(self, images, odom):
        time.sleep(self.seconds)
        return super().infer(images, odom)


def make_flight(renderer, seed: int = 0, start_clock: float = 1000.0):
    look = sample_look(np.random.default_rng(seed), headwear="none")
    flight = SimFlight(renderer, look, seed=seed)
    clock = VirtualClock(start_clock)
    return flight, clock, SimCamera(flight, clock), SimLink(flight, clock)
