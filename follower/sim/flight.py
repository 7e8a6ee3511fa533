"""A simulated flight: a user, the drone and the room, advanced in time by whoever flies it.

The daemon's simulated camera and link (follower.sim.devices), the simulated vehicles and the closed-loop
experiments share one `SimFlight`. Time is whatever the caller's clock says: `advance_to(t)` steps
the drone at a fixed physics rate with the last command it was sent, so a virtual clock runs a
flight as fast as the CPU allows and a monotonic clock runs it in real time, with identical physics.

The camera delivers what happened `camera_latency` ago (capture, encoding, radio, decoding), so the
flight keeps a short history of snapshots.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from follower.core.types import HOVER
from follower.sim.drone import Drone, DroneParams
from follower.sim.state import CameraState, Lighting, PersonLook, PersonState, Snapshot, head_centre, relative_pose


@dataclass(frozen=True)
class ScriptedUser:
    """A repeatable user for demos and comparisons: a cycle of standing, walking and turning.

    Positions are world metres, starting at `origin` and facing -x (towards a drone placed on the -x
    side). Every approach flown in a demo segment meets the same cycle.
    """

    origin: tuple[float, float] = (1.0, 0.0)
    cycle: float = 24.0  # s

    def state(self, t: float) -> PersonState:
        t = t % self.cycle
        x0, y0 = self.origin
        facing = math.pi  # towards -x
        x, y, body, neck = x0, y0, facing, 0.0
        if t < 4.0:  # stand, look around a little
            neck = 0.35 * math.sin(1.5 * t)
        elif t < 9.0:  # sidestep 1.2 m to their right (+y, the drone's left), facing the drone
            y = y0 + 1.2 * _smooth((t - 4.0) / 5.0)
        elif t < 12.0:  # turn on the spot by 60 degrees
            y = y0 + 1.2
            body = facing + math.radians(60) * _smooth((t - 9.0) / 3.0)
        elif t < 17.0:  # walk back while turned, then turn back
            y = y0 + 1.2 - 1.2 * _smooth((t - 12.0) / 5.0)
            body = facing + math.radians(60) * (1.0 - _smooth((t - 12.0) / 5.0))
        elif t < 20.0:  # step towards the drone, then back
            x = x0 - 0.6 * math.sin(math.pi * (t - 17.0) / 3.0)
        else:  # look over the shoulder
            neck = -0.9 * math.sin(math.pi * (t - 20.0) / 4.0)
        return PersonState(x=x, y=y, body_yaw=body, head_yaw=body + neck)


def _smooth(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


class SimFlight:
    def __init__(
        self,
        renderer,
        look: PersonLook,
        *,
        user: ScriptedUser | None = None,
        seed: int = 0,
        drone_params: DroneParams = DroneParams(),
        start: tuple[float, float, float, float] = (-0.5, 0.0, 1.5, 0.0),  # x, y, z, yaw
        camera_latency: float = 0.06,
        physics_dt: float = 1.0 / 120.0,
        lighting: Lighting = Lighting(),
    ):
        self.renderer = renderer
        self.look = look
        self.user = user or ScriptedUser()
        self.lighting = lighting
        self.camera_latency = camera_latency
        self.physics_dt = physics_dt
        rng = np.random.default_rng(seed)
        self.drone = Drone(rng, drone_params, position=start[:3], yaw=start[3])
        self.command = HOVER.as_array()
        self.landing = False
        self.t0: float | None = None  # the caller's clock time of the flight's time 0
        self._history: deque[tuple[float, CameraState, PersonState]] = deque(maxlen=256)
        self._record()
        if renderer is not None:
            renderer.new_session([look], np.random.default_rng(seed + 1))

    # -- time ----------------------------------------------------------------------------------

    def _local(self, t: float) -> float:
        if self.t0 is None:
            self.t0 = t
        return t - self.t0

    def advance_to(self, t: float) -> None:
        """Step the physics up to the caller's clock time t."""
        target = self._local(t)
        while self.drone.state.t + self.physics_dt <= target + 1e-9:
            u = self.command
            if self.landing:
                u = np.array([0.0, 0.0, -0.5, 0.0])
            self.drone.step(u, self.physics_dt)
            if self.landing and self.drone.state.position[2] <= 0.05:
                self.drone.state.position[2] = 0.0
                self.drone.state.velocity[:] = 0.0
            self._record()

    def place(self, t: float, position, velocity, yaw: float, tilt, wz: float) -> None:
        """Put the drone where an outside source (a vehicle's telemetry) says it was at the caller's
        clock time t, instead of stepping the physics, and record what the camera saw then. A time
        before the last one recorded starts the history afresh (the source restarted its clock)."""
        s = self.drone.state
        local = self._local(t)
        if local < s.t:
            self._history.clear()
        s.t = local
        s.position[:] = position
        s.velocity[:] = velocity
        s.yaw = float(yaw)
        s.tilt[:] = tilt
        s.wz = float(wz)
        self._record()

    def _record(self) -> None:
        t = self.drone.state.t
        self._history.append((t, self.drone.camera(), self.user.state(t)))

    def to_clock(self, local: float) -> float:
        return (self.t0 or 0.0) + local

    # -- what the vehicle and the camera see ---------------------------------------------------

    @property
    def landed(self) -> bool:
        return self.drone.state.position[2] <= 0.05

    def snapshot(self, delay: float) -> tuple[float, Snapshot]:
        """The scene as it was `delay` seconds ago (flight time of it, snapshot)."""
        want = self.drone.state.t - delay
        t, camera, person = self._history[0]
        for t_i, cam_i, person_i in self._history:
            if t_i > want + 1e-9:
                break
            t, camera, person = t_i, cam_i, person_i
        return t, Snapshot(camera=camera, people=((self.look, person),), lighting=self.lighting)

    def render_delayed(self) -> tuple[float, np.ndarray]:
        """(flight time of capture, image) of the frame the camera delivers now."""
        t, snap = self.snapshot(self.camera_latency)
        return t, self.renderer.render(snap)

    def truth(self) -> np.ndarray:
        """The true head pose (x, y, z, theta) relative to the drone now."""
        return relative_pose(self.look, self.user.state(self.drone.state.t), self.drone.camera())

    def errors(self, distance: float = 1.5) -> tuple[float, float, float]:
        """How far the drone is from where it should be: (|horizontal distance - distance|, |azimuth
        of the head| (not facing it), |theta| (not in front of the face)), in m, rad, rad."""
        x, y, _, theta = self.truth()
        return abs(math.hypot(x, y) - distance), abs(math.atan2(y, x)), abs(theta)

    def head_world(self) -> np.ndarray:
        return head_centre(self.look, self.user.state(self.drone.state.t))
