"""The in-process simulated world as the daemon's camera and link (`kind = "sim"` for both).

Both implement follower.core.io: their `run()` tasks advance the shared SimFlight on the daemon's clock
(the link steps the physics at the flight's rate, the camera renders at its frame rate), and `latest()`
only hands out what those tasks stored, so it never steps physics or renders. On the virtual clock the
world moves exactly as on the wall clock, only faster.

The link's odometry is what a Bebop reports: optical-flow (vx, vy) in the yaw frame at about 5 Hz, held
between updates, time-stamped when it was measured; position, world velocity and yaw (for the fence) are
the simulated truth, standing in for the motion-capture or local position estimate a real arena has.
The camera delivers what the front camera saw `camera_latency` ago.
"""

from __future__ import annotations

import asyncio

import numpy as np

from follower.core.io import Connection, Frame, LinkHealth, OdometrySample, VideoHealth
from follower.core.types import HOVER, Odometry
from follower.sim.flight import ScriptedUser, SimFlight


class SimLink:
    def __init__(self, flight: SimFlight, clock):
        self.flight = flight
        self.clock = clock
        self.sent = 0  # commands received, for tests and the demo summary
        self._sample: OdometrySample | None = None
        self._closed = asyncio.Event()

    async def run(self) -> None:
        """Step the physics at the flight's rate and publish the odometry, until close()."""
        next_step = self.clock.now()
        while not self._closed.is_set():
            now = self.clock.now()
            self.flight.advance_to(now)
            self._publish(now)
            next_step += self.flight.physics_dt
            await self.clock.sleep_until(next_step)

    def _publish(self, now: float) -> None:
        f = self.flight
        d = f.drone
        if not np.isfinite(d.odometry_time):
            return
        vx, vy = d.odometry()
        s = d.state
        odometry = Odometry(
            vx=float(vx),
            vy=float(vy),
            yaw=float(s.yaw),
            position=tuple(float(v) for v in s.position),
            velocity_world=tuple(float(v) for v in s.velocity),
        )
        self._sample = OdometrySample(odometry, f.to_clock(d.odometry_time), received=now, landed=f.landed)

    def latest(self) -> OdometrySample | None:
        return self._sample

    def health(self, now: float) -> LinkHealth:
        received = self._sample.received if self._sample else None
        return LinkHealth(Connection.CONNECTED if received is not None else Connection.CONNECTING, received,
                          accepts_commands=True, mode="sim", armed=True, airborne=not self.flight.landed)

    def send(self, command, now: float) -> None:
        self.flight.advance_to(now)  # the new command acts from now on
        self.flight.command = np.asarray(command, dtype=np.float64).copy()
        self.flight.landing = False
        self.sent += 1

    def hover(self, now: float) -> None:
        self.send(HOVER.as_array(), now)

    def land(self, now: float) -> None:
        self.flight.advance_to(now)
        self.flight.landing = True

    def vehicle(self, action: str, now: float) -> tuple[bool, str]:
        return False, (f"{action}: the in-process simulated drone is always flying and has no modes; "
                       "`follower sim vehicle` simulates a vehicle with arming, take-off and modes")

    def close(self) -> None:
        self._closed.set()


class SimCamera:
    """Renders the flight's front camera at a fixed frame rate; only the newest frame is kept."""

    def __init__(self, flight: SimFlight, clock, *, fps: float = 30.0):
        self.flight = flight
        self.clock = clock
        self.frame_period = 1.0 / fps
        self._frame: Frame | None = None
        self._seq = 0
        self._closed = asyncio.Event()
        self._subscribers: list = []

    def subscribe(self, callback) -> None:
        """callback() after each new frame (follower.core.io.FrameSource): called in the loop, at once."""
        self._subscribers.append(callback)

    async def run(self) -> None:
        start = self.clock.now()
        while not self._closed.is_set():
            now = self.clock.now()
            f = self.flight
            f.advance_to(now)
            t, image = f.render_delayed()
            self._frame = Frame(image=image, time=f.to_clock(t), seq=self._seq, received=now)
            self._seq += 1
            for callback in self._subscribers:
                callback()
            # Absolute times (not a running sum): the frames, and the ticks they trigger, do not drift.
            await self.clock.sleep_until(start + self._seq * self.frame_period)

    def latest(self) -> Frame | None:
        return self._frame

    def health(self, now: float) -> VideoHealth:
        received = self._frame.received if self._frame else None
        return VideoHealth(Connection.CONNECTED if received is not None else Connection.CONNECTING, received,
                           frames=self._seq)

    def close(self) -> None:
        self._closed.set()


def simulated_world(seed: int, clock, renderer=None, standoff: float | None = None):
    """A SimFlight with a scripted user, and the camera and link that fly it (on `clock`). `standoff`:
    the drone starts this far in front of the user (default: where controller C holds it, 1.5 m)."""
    from follower.sim.person import sample_look
    from follower.sim.render import Renderer  # MuJoCo: imported only when a world is built

    look = sample_look(np.random.default_rng(seed), headwear="none")
    extra = {}
    if standoff is not None:  # the scripted user faces -x from its origin; the drone faces +x
        extra["start"] = (ScriptedUser().origin[0] - float(standoff), ScriptedUser().origin[1], 1.5, 0.0)
    flight = SimFlight(renderer or Renderer(), look, seed=seed, **extra)
    return flight, SimCamera(flight, clock), SimLink(flight, clock)
