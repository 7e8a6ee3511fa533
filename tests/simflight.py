"""Shared pieces for tests that fly the simulated world: a renderer-backed flight, its camera and link,
and broken policies implemented in Python (on top of the privileged TruePosePolicy)."""

from __future__ import annotations

import time

import numpy as np

from follower.daemon.clock import VirtualClock
from follower.policy.base import Outputs
from follower.sim.devices import simulated_world
from follower.sim.oracle import TruePosePolicy


class NanPolicy(TruePosePolicy):
    def infer(self, images, odom):
        return Outputs(np.full((len(images), 4), np.nan))


class ResetCountingPolicy(TruePosePolicy):
    """Flies the true pose and counts how often the daemon told it to forget (Policy.reset)."""

    def __init__(self, flight, name: str = "counting"):
        super().__init__(flight, name)
        self.resets = 0

    def reset(self):
        self.resets += 1


class SlowPolicy(TruePosePolicy):
    def __init__(self, flight, seconds: float, name: str = "slow"):
        super().__init__(flight, name)
        self.seconds = seconds

    def infer(self, images, odom):
        time.sleep(self.seconds)
        return super().infer(images, odom)


def make_flight(renderer, seed: int = 0, start_clock: float = 1000.0):
    clock = VirtualClock(start_clock)
    flight, camera, link = simulated_world(seed, clock, renderer)
    return flight, clock, camera, link
