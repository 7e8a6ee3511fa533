"""The in-process simulated vehicle link: commands go to a SimFlight's drone, odometry comes back.

Odometry is what a Bebop reports: optical-flow (vx, vy) in the yaw frame at about 5 Hz, held between
updates, time-stamped when it was measured; position, world velocity and yaw (for the fence) are the
simulated truth, standing in for the motion-capture or local position estimate a real arena has.
"""

from __future__ import annotations

import numpy as np

from follower.core.types import Odometry
from follower.daemon.interfaces import OdometrySample
from follower.sim.flight import SimFlight


class SimLink:
    def __init__(self, flight: SimFlight, clock):
        self.flight = flight
        self.clock = clock
        self.sent = 0  # commands received, for tests and the demo summary

    def latest(self) -> OdometrySample | None:
        f = self.flight
        f.advance_to(self.clock.now())
        d = f.drone
        if not np.isfinite(d.odometry_time):
            return None
        vx, vy = d.odometry()
        s = d.state
        odometry = Odometry(
            vx=float(vx),
            vy=float(vy),
            yaw=float(s.yaw),
            position=tuple(float(v) for v in s.position),
            velocity_world=tuple(float(v) for v in s.velocity),
        )
        return OdometrySample(odometry, f.to_clock(d.odometry_time), landed=f.landed)

    def send(self, command, now: float) -> None:
        self.flight.advance_to(now)
        self.flight.command = np.asarray(command, dtype=np.float64).copy()
        self.flight.landing = False
        self.sent += 1

    def hover(self, now: float) -> None:
        self.send(np.zeros(4), now)

    def land(self, now: float) -> None:
        self.flight.advance_to(now)
        self.flight.landing = True

    def close(self) -> None:
        pass
