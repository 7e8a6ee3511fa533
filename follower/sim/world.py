"""One simulated session's world without pixels: the target user, bystanders, lights and the drone.

`World.snapshot()` is what the renderer draws now; `World.step(u, dt)` advances people, lights and the
drone flown with command u (yaw frame, SI). Acquisition flies it with `AcquisitionController`
(from the true state); the daemon's simulated vehicle can fly it with any policy.

Randomness: each part gets its own child of the session's SeedSequence, so changing how one part
draws does not reshuffle the others.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from follower.core.fence import Fence, clamp
from follower.core.motion import CONTROL_PERIOD
from follower.core.types import world_to_yaw, wrap_angle
from follower.sim.drone import Drone, DroneParams, DroneState
from follower.sim.person import BYSTANDER, TARGET, PersonMotion, nearest_first, place_bystanders, sample_look
from follower.sim.state import Lighting, PersonLook, Snapshot, head_centre, relative_pose

ROOM_HALF = 5.0  # m, the room is 10 x 10 m
CEILING = 3.0  # m
# Where the acquisition drone may fly: well inside the walls so the camera never sees through them.
ACQ_FENCE = Fence(
    x=(-4.4, 4.4),
    y=(-4.4, 4.4),
    z=(0.5, 2.5),
    margin=0.5,
    eta=1.0,
    tau=0.4,
    delay=0.1,
    a_max=2.8,
    a_brake=2.0,
    dt=CONTROL_PERIOD,
    vz_max=1.0,
    wz_max=1.75,
)


@dataclass(frozen=True)
class Conditions:
    """What a session's room holds besides the user and the drone. The defaults are the standard test
    set's; the robustness sets and the broad training data change them."""

    bystanders: tuple[int, int] | None = None  # how many, drawn uniformly; None: 0-3 at 30/30/25/15 %
    crowd_behind: float = 0.0  # share of sessions whose bystanders start behind the user, in the camera's view
    dark_gap_s: float = 50.0  # mean time between very dark spells
    dark_seconds: tuple[float, float] = (1.0, 4.0)  # how long a dark spell lasts
    dark_level: tuple[float, float] = (Lighting.dark_level, Lighting.dark_level)  # light left in one

    def __post_init__(self):
        if self.bystanders is not None and not (0 <= self.bystanders[0] <= self.bystanders[1] <= MAX_BYSTANDERS):
            raise ValueError(f"bystanders must be MIN <= MAX within [0, {MAX_BYSTANDERS}], got {self.bystanders}")
        if not 0 <= self.crowd_behind <= 1:
            raise ValueError(f"crowd_behind is a share of sessions in [0, 1], got {self.crowd_behind}")
        if not (self.dark_gap_s > 0 and 0 < self.dark_seconds[0] <= self.dark_seconds[1]
                and 0 < self.dark_level[0] <= self.dark_level[1] <= 1):
            raise ValueError(f"dark spells need a gap > 0, 0 < seconds MIN <= MAX and 0 < level MIN <= MAX <= 1, "
                             f"got {self.dark_gap_s}, {self.dark_seconds}, {self.dark_level}")


MAX_BYSTANDERS = 3  # the renderer draws four people at most


class LightingSchedule:
    """Two overhead lights and two movable spots, toggled and moved at random; rare very dark spells."""

    WARM, WHITE, COOL = (1.0, 0.82, 0.62), (1.0, 1.0, 1.0), (0.75, 0.87, 1.0)

    def __init__(self, rng: np.random.Generator, conditions: Conditions = Conditions()):
        self.rng = rng
        self.conditions = conditions
        self.dark_level = conditions.dark_level[0]
        self.overhead = [bool(rng.random() < 0.8), bool(rng.random() < 0.8)]
        self.spot = [bool(rng.random() < 0.6), bool(rng.random() < 0.6)]
        self.spot_pos = [self._random_spot_pos(), self._random_spot_pos()]
        self.spot_goal = [p.copy() for p in self.spot_pos]
        self.spot_speed = [0.5, 0.5]
        self.spot_color = [self._random_color(), self._random_color()]
        self.dark_left = 0.0
        self._ensure_one_on()

    def _random_spot_pos(self) -> np.ndarray:
        r = self.rng
        return np.array([r.uniform(-4.5, 4.5), r.uniform(-4.5, 4.5), r.uniform(1.2, 2.8)])

    def _random_color(self) -> tuple[float, float, float]:
        base = (self.WARM, self.WHITE, self.COOL)[int(self.rng.integers(3))]
        k = float(self.rng.uniform(0.55, 1.0))
        return (base[0] * k, base[1] * k, base[2] * k)

    def _ensure_one_on(self) -> None:
        if not (any(self.overhead) or any(self.spot)):
            self.overhead[int(self.rng.integers(2))] = True

    def _event(self, rate: float, dt: float) -> bool:
        return bool(self.rng.random() < rate * dt)

    def step(self, dt: float) -> None:
        for i in range(2):
            # Lights go off less often than they come back on: overheads are on about 80% of the
            # time, spots about 60%, so sessions are mostly lit, with dim stretches.
            if self._event(1 / 15 if not self.overhead[i] else 1 / 60, dt):
                self.overhead[i] = not self.overhead[i]
            if self._event(1 / 20 if not self.spot[i] else 1 / 30, dt):
                self.spot[i] = not self.spot[i]
            if self._event(1 / 8, dt):
                self.spot_goal[i] = self._random_spot_pos()
                self.spot_speed[i] = float(self.rng.uniform(0.3, 1.5))
                if self.rng.random() < 0.2:  # carried across the room at once
                    self.spot_pos[i] = self.spot_goal[i].copy()
            if self._event(1 / 60, dt):
                self.spot_color[i] = self._random_color()
            d = self.spot_goal[i] - self.spot_pos[i]
            n = float(np.linalg.norm(d))
            step = self.spot_speed[i] * dt
            self.spot_pos[i] = self.spot_goal[i].copy() if n <= step else self.spot_pos[i] + d * (step / n)
        self._ensure_one_on()
        if self.dark_left > 0:
            self.dark_left = max(0.0, self.dark_left - dt)
        elif self._event(1 / self.conditions.dark_gap_s, dt):
            self.dark_left = float(self.rng.uniform(*self.conditions.dark_seconds))
            lo, hi = self.conditions.dark_level
            if hi > lo:  # no draw at a fixed level: default sessions stay what they were
                self.dark_level = float(np.exp(self.rng.uniform(np.log(lo), np.log(hi))))

    @property
    def lighting(self) -> Lighting:
        return Lighting(
            overhead_on=(self.overhead[0], self.overhead[1]),
            spot_on=(self.spot[0], self.spot[1]),
            spot_pos=tuple(tuple(float(v) for v in p) for p in self.spot_pos),  # type: ignore[arg-type]
            spot_color=(self.spot_color[0], self.spot_color[1]),
            dark=self.dark_left > 0,
            dark_level=self.dark_level,
        )

    @property
    def code(self) -> int:
        """Bit mask for the dataset: 1, 2 overhead lights; 4, 8 spots; 16 dark spell."""
        bits = self.overhead + self.spot + [self.dark_left > 0]
        return sum(1 << i for i, b in enumerate(bits) if b)


@dataclass(frozen=True)
class AcqParams:
    distance: tuple[float, float] = (1.0, 2.0)  # m, range of the standoff distance
    lead: float = 0.5  # s, anticipate the head this far ahead
    eta: float = 0.8  # s, time constant to reach the standoff point
    tau: float = 0.35  # s, time constant of the velocity loop
    v_max: float = 2.0  # m/s
    a_max: float = 2.5  # m/s^2 (about 14 degrees of tilt)
    tau_yaw: float = 0.3  # s
    tau_z: float = 0.6  # s
    min_distance: float = 0.9  # m, back off if the head is closer than this
    keep_out: float = 0.5  # m, asks to close on the head no faster than it could stop this far from it
    schedule: float = 8.0  # s, mean time between new offsets
    # Look-away spells per minute (0: none, as in the standard test set): the drone turns 60-180 degrees
    # away from the user for 1.5-4 s and back, so the camera sees the room and bystanders without them.
    look_away: float = 0.0


def go_around(v_des: np.ndarray, head_vel: np.ndarray, rel: np.ndarray, keep_out: float, brake: float) -> np.ndarray:
    """The desired velocity `v_des` (world xy) limited so that the drone, at `rel` from the head
    (drone minus head, xy), closes on it no faster than it can stop `keep_out` from it braking at
    `brake` (m/s^2); the approach it may not make turns into motion around the head, on the side the
    desired velocity already leans to. Without it a goal on the far side of the user (they turned
    their back) would be flown to in a straight line, through their head: a crash in the real world,
    and frames from inside a head in the data."""
    d = float(np.hypot(*rel))
    if d < 1e-6:
        return v_des
    out = rel / d  # from the head towards the drone
    v_rel = v_des - head_vel
    closing = -float(v_rel @ out)
    limit = math.sqrt(2.0 * brake * max(d - keep_out, 0.0))
    if closing <= limit:
        return v_des
    tangent = np.array([-out[1], out[0]])
    lean = float(v_rel @ tangent)
    side = 1.0 if lean >= 0 else -1.0
    excess = closing - limit
    return v_des + excess * out + side * excess * tangent


class AcquisitionController:
    """C_acq: flies the drone in front of the user's face from the TRUE state, as the authors'
    motion-capture controller did while recording.

    It anticipates the head (feed-forward of its velocity, standoff point predicted `lead` ahead)
    and wanders: the standoff distance drifts between 1.0 and 2.0 m, and slow offsets of the
    viewing angle, height and heading make the head appear at many places in the image. It is
    limited like the vehicle, so quick turns and dashes leave it behind for a while. With
    `look_away` it also turns away from the user now and then (frames of the room without them).
    """

    def __init__(self, rng: np.random.Generator, params: AcqParams = AcqParams(), fence: Fence = ACQ_FENCE):
        self.rng = rng
        self.p = params
        self.fence = fence
        self.distance = float(rng.uniform(*params.distance))
        self.side = 0.0  # rad, viewing angle off the face's axis
        self.dz = 0.0  # m, height offset
        self.dyaw = 0.0  # rad, heading offset
        self._goals = (self.distance, 0.0, 0.0, 0.0)
        self._next = 0.0
        self.t = 0.0
        self.away = 0.0  # rad, the look-away heading offset (0 between spells)
        self._away_until = 0.0
        # No draws while look_away is 0: a session's data is what it was before look-away existed.
        self._next_away = float(rng.exponential(60.0 / params.look_away)) if params.look_away > 0 else math.inf

    def _update_schedule(self, dt: float) -> None:
        r = self.rng
        if self.t >= self._next:
            self._goals = (
                float(r.uniform(*self.p.distance)),
                float(r.normal(0.0, 0.25)),
                float(r.normal(0.0, 0.2)),
                float(r.normal(0.0, 0.15)),
            )
            self._next = self.t + float(r.exponential(self.p.schedule))
        if self.t >= self._next_away:  # a look-away spell begins
            self.away = float(r.choice([-1.0, 1.0]) * r.uniform(math.radians(60), math.pi))
            self._away_until = self.t + float(r.uniform(1.5, 4.0))
            self._next_away = self._away_until + float(r.exponential(60.0 / self.p.look_away))
        elif self.t >= self._away_until:
            self.away = 0.0
        k = 1.0 - math.exp(-dt / 2.0)
        self.distance += (self._goals[0] - self.distance) * k
        self.side += (self._goals[1] - self.side) * k
        self.dz += (self._goals[2] - self.dz) * k
        self.dyaw += (self._goals[3] - self.dyaw) * k

    def control(self, drone: DroneState, head_xyz, head_vel_xy, head_yaw: float, dt: float) -> np.ndarray:
        """Command (ax, ay, vz, wz) in the drone's yaw frame."""
        self._update_schedule(dt)
        self.t += dt
        p = self.p
        head = np.asarray(head_xyz, dtype=np.float64)
        hv = np.asarray(head_vel_xy, dtype=np.float64)
        pos, vel = drone.position, drone.velocity
        ahead = head[:2] + p.lead * hv
        face = head_yaw + self.side
        goal = ahead + self.distance * np.array([math.cos(face), math.sin(face)])
        lo = np.array([self.fence.x[0], self.fence.y[0]]) + 0.2
        hi = np.array([self.fence.x[1], self.fence.y[1]]) - 0.2
        goal = np.clip(goal, lo, hi)
        v_des = hv + (goal - pos[:2]) / p.eta
        rel = pos[:2] - head[:2]
        d = float(np.hypot(*rel))
        v_des = go_around(v_des, hv, rel, p.keep_out, 0.8 * p.a_max)
        if d < p.min_distance:  # too close to the face: back off first
            v_des = v_des + (p.min_distance - d) / 0.2 * rel / max(d, 1e-6)
        speed = float(np.hypot(*v_des))
        if speed > p.v_max:
            v_des *= p.v_max / speed
        a = (v_des - vel[:2]) / p.tau
        n = float(np.hypot(*a))
        if n > p.a_max:
            a *= p.a_max / n
        a_yaw = world_to_yaw(a, drone.yaw)
        vz = (head[2] + self.dz - pos[2]) / p.tau_z
        look = head[:2] + 0.3 * hv - pos[:2]
        azimuth = math.atan2(look[1], look[0]) + self.dyaw + self.away
        wz = float(wrap_angle(azimuth - drone.yaw)) / p.tau_yaw
        u = np.array([a_yaw[0], a_yaw[1], vz, wz])
        return clamp(u, pos, vel, drone.yaw, self.fence)


class World:
    """Target user, bystanders, lights and drone of one session."""

    def __init__(
        self,
        seed_seq: np.random.SeedSequence,
        *,
        n_bystanders: int | None = None,
        look: PersonLook | None = None,
        headwear: str | None = None,
        drone_params: DroneParams = DroneParams(),
        caution_time: float = TARGET.caution_time,
        acquisition: AcqParams = AcqParams(),
        conditions: Conditions = Conditions(),
    ):
        (s_look, s_motion, s_by, s_light, s_drone, s_acq, self.render_seed, self.artifact_seed) = seed_seq.spawn(8)
        rng_look = np.random.default_rng(s_look)
        rng_by = np.random.default_rng(s_by)
        self.look = look if look is not None else sample_look(rng_look, headwear=headwear)
        motion_rng = np.random.default_rng(s_motion)
        x, y = motion_rng.uniform(-2.5, 2.5, 2)
        yaw = float(motion_rng.uniform(-math.pi, math.pi))
        profile = TARGET if caution_time == TARGET.caution_time else replace(TARGET, caution_time=caution_time)
        self.person = PersonMotion(motion_rng, x=float(x), y=float(y), yaw=yaw, profile=profile)
        head = head_centre(self.look, self.person.state)
        # The drone starts in front of the face at about 1.5 m, facing it (as after take-off).
        start = head[:2] + 1.5 * np.array([math.cos(yaw), math.sin(yaw)])
        start = np.clip(start, -4.2, 4.2)
        to_head = head[:2] - start
        self.drone = Drone(
            np.random.default_rng(s_drone),
            drone_params,
            position=(float(start[0]), float(start[1]), float(head[2])),
            yaw=math.atan2(to_head[1], to_head[0]),
        )
        if n_bystanders is None and conditions.bystanders is None:
            n_bystanders = int(rng_by.choice(4, p=(0.3, 0.3, 0.25, 0.15)))
        elif n_bystanders is None:
            n_bystanders = int(rng_by.integers(conditions.bystanders[0], conditions.bystanders[1] + 1))
        # No draw without crowds behind: default sessions stay what they were.
        behind = conditions.crowd_behind > 0 and bool(rng_by.random() < conditions.crowd_behind)
        spots = place_bystanders(rng_by, n_bystanders, self.person.pos, start, behind=behind)
        self.bystanders = [
            (
                sample_look(rng_by),
                PersonMotion(
                    np.random.default_rng(rng_by.integers(2**63)),
                    x=bx,
                    y=by,
                    yaw=float(rng_by.uniform(-math.pi, math.pi)),
                    profile=BYSTANDER,
                ),
            )
            for bx, by in spots
        ]
        self.lights = LightingSchedule(np.random.default_rng(s_light), conditions)
        self.acq = AcquisitionController(np.random.default_rng(s_acq), acquisition)
        self.t = 0.0

    @property
    def looks(self) -> list[PersonLook]:
        """Target first, then bystanders: what the renderer is told at the session's start."""
        return [self.look] + [look for look, _ in self.bystanders]

    def snapshot(self) -> Snapshot:
        cam = self.drone.camera()
        people = nearest_first(
            (self.look, self.person.state),
            [(look, m.state) for look, m in self.bystanders],
            (cam.x, cam.y),
        )
        return Snapshot(camera=cam, people=people, lighting=self.lights.lighting)

    def pose(self) -> np.ndarray:
        return relative_pose(self.look, self.person.state, self.drone.camera())

    def acq_control(self, dt: float) -> np.ndarray:
        st = self.person.state
        return self.acq.control(self.drone.state, head_centre(self.look, st), self.person.velocity, st.head_yaw, dt)

    def step(self, u, dt: float) -> None:
        """Advance everything by dt, flying the drone with u = (ax, ay, vz, wz)."""
        self.person.step(dt)
        cam = self.drone.camera()
        d_target = math.hypot(self.person.pos[0] - cam.x, self.person.pos[1] - cam.y)
        for _, m in self.bystanders:
            # Bystanders keep clear of the drone, well beyond the target's distance.
            m.step(dt, avoid=(np.array([cam.x, cam.y]), d_target + 1.0))
        self.lights.step(dt)
        self.drone.step(u, dt)
        self.t += dt
