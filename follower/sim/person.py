"""People in the simulated room: what they look like (`sample_look`) and how they move (`PersonMotion`).

The target user acts like the paper's volunteers: walks about, turns on the spot, looks around
(head relative to body), crouches, sidesteps, and now and then tries to shake the drone off with a
quick turn or a dash. Early in a session people are cautious (slow, nothing sudden), as users were
while they got used to a drone flying 1.5 m from their face.

Bystanders use the same model with a calm profile (stand, stroll, look around) and keep away from
the drone, so that the target stays the nearest person (`nearest_first` makes it a guarantee).

Motion is a sequence of activities, each with its own goal; the body's velocity follows the goal
velocity with a bounded acceleration and the facing turns with a bounded rate, so trajectories are
smooth at 30 Hz. Everything draws from the rng it is given: the same seed gives the same motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from follower.core.types import wrap_angle
from follower.sim.state import PersonLook, PersonState

ROOM_LIMIT = 4.0  # m: people stay within +-ROOM_LIMIT on x and y (the room is 10 x 10 m)
WAYPOINT_LIMIT = 3.3  # m: where walks aim, leaving room to sidestep and dash near the walls

HEADWEAR = ("none", "cap", "headband", "beanie")

# (r, g, b) anchors, ordered so that neighbours blend into plausible tones: a person's skin and hair
# are drawn anywhere between two neighbouring anchors, then jittered, so no two sessions match.
_SKIN = ((0.98, 0.84, 0.74), (0.96, 0.80, 0.69), (0.87, 0.67, 0.52), (0.76, 0.57, 0.42), (0.62, 0.44, 0.31),
         (0.55, 0.38, 0.26), (0.36, 0.24, 0.16), (0.25, 0.16, 0.11))
_HAIR = ((0.04, 0.03, 0.03), (0.08, 0.06, 0.05), (0.25, 0.15, 0.08), (0.45, 0.30, 0.15), (0.62, 0.45, 0.25),
         (0.75, 0.60, 0.35), (0.88, 0.78, 0.55))
_HAIR_OTHER = ((0.55, 0.22, 0.08), (0.55, 0.55, 0.55), (0.85, 0.85, 0.83))  # red, grey, white
_HAIR_DYED = ((0.6, 0.1, 0.3), (0.15, 0.25, 0.6), (0.45, 0.15, 0.55), (0.2, 0.5, 0.35), (0.9, 0.5, 0.7))


def _jitter(rng: np.random.Generator, rgb, amount: float) -> tuple[float, float, float]:
    c = np.clip(np.asarray(rgb) + rng.normal(0.0, amount, 3), 0.0, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]))


def _clothing(rng: np.random.Generator) -> tuple[float, float, float]:
    """Mostly muted clothes, some saturated, some near black or white."""
    kind = rng.random()
    if kind < 0.15:
        v = float(rng.uniform(0.03, 0.15))
        return _jitter(rng, (v, v, v), 0.02)
    if kind < 0.25:
        v = float(rng.uniform(0.8, 0.97))
        return _jitter(rng, (v, v, v), 0.02)
    hue = rng.uniform(0.0, 1.0)
    sat = rng.uniform(0.2, 0.9) if kind < 0.8 else rng.uniform(0.05, 0.25)
    val = rng.uniform(0.25, 0.9)
    # HSV -> RGB without colorsys so the draw stays in numpy.
    k = (np.array([5.0, 3.0, 1.0]) + hue * 6.0) % 6.0
    rgb = val - val * sat * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]))


def _blend(rng: np.random.Generator, anchors) -> tuple[float, float, float]:
    """A colour anywhere on the polyline through `anchors`."""
    t = float(rng.uniform(0.0, len(anchors) - 1))
    i = min(int(t), len(anchors) - 2)
    c = np.asarray(anchors[i]) * (1 - (t - i)) + np.asarray(anchors[i + 1]) * (t - i)
    return (float(c[0]), float(c[1]), float(c[2]))


def _hair(rng: np.random.Generator) -> tuple[float, float, float]:
    r = rng.random()
    if r < 0.82:
        base = _blend(rng, _HAIR)
    elif r < 0.95:
        base = _HAIR_OTHER[int(rng.integers(len(_HAIR_OTHER)))]
    else:
        base = _HAIR_DYED[int(rng.integers(len(_HAIR_DYED)))]
    return _jitter(rng, base, 0.03)


def sample_look(rng: np.random.Generator, *, headwear: str | None = None) -> PersonLook:
    """A random person: height 1.55-1.97 m, body width, skin, hair, clothes, headwear."""
    headwear = headwear if headwear is not None else str(rng.choice(HEADWEAR, p=(0.5, 0.2, 0.15, 0.15)))
    if headwear not in HEADWEAR:
        raise ValueError(f"headwear must be one of {HEADWEAR}, got {headwear!r}")
    if headwear == "cap" and rng.random() < 0.5:
        hw_color = (0.04, 0.04, 0.04)  # the paper's users wore a black cap; other people wear any
    elif headwear != "none":
        hw_color = _clothing(rng)
    else:
        hw_color = (0.05, 0.05, 0.05)
    return PersonLook(
        height=float(rng.uniform(1.55, 1.97)),
        width=float(rng.uniform(0.34, 0.54)),
        skin=_jitter(rng, _blend(rng, _SKIN), 0.025),
        hair=_hair(rng),
        shirt=_clothing(rng),
        trousers=_clothing(rng),
        headwear=headwear,
        headwear_color=hw_color,
    )


@dataclass(frozen=True)
class Profile:
    """How a kind of person moves: activity weights and limits."""

    weights: dict[str, float]
    walk_speed: tuple[float, float]  # m/s
    turn_rate: tuple[float, float]  # rad/s for ordinary turns
    accel: float  # m/s^2, ordinary
    caution_time: float  # s, time for caution to wear off (0: never cautious)


TARGET = Profile(
    weights={
        "stand": 1.6,
        "walk": 2.2,
        "turn": 1.4,
        "sidestep": 1.0,
        "backstep": 0.5,
        "crouch": 0.6,
        "circle": 0.8,
        "quick_turn": 0.5,  # aggressive
        "dash": 0.45,  # aggressive
        "feint": 0.35,  # aggressive
    },
    walk_speed=(0.4, 1.2),
    turn_rate=(0.8, 2.0),
    accel=1.6,
    caution_time=25.0,
)

BYSTANDER = Profile(
    weights={"stand": 3.0, "walk": 1.5, "turn": 0.6},
    walk_speed=(0.3, 0.9),
    turn_rate=(0.5, 1.2),
    accel=1.0,
    caution_time=0.0,
)

AGGRESSIVE = frozenset({"quick_turn", "dash", "feint"})


class PersonMotion:
    """One person's motion at a fixed tick (30 Hz in acquisition). `step(dt)` advances it."""

    def __init__(
        self,
        rng: np.random.Generator,
        *,
        x: float = 0.0,
        y: float = 0.0,
        yaw: float = 0.0,
        profile: Profile = TARGET,
        limit: float = ROOM_LIMIT,
    ):
        self.rng = rng
        self.profile = profile
        self.limit = limit
        self.t = 0.0
        self.pos = np.array([x, y], dtype=np.float64)
        self.vel = np.zeros(2)
        self.body_yaw = float(yaw)
        self.neck = 0.0  # head yaw relative to body
        self.pitch = 0.0  # head pitch and roll (drawn only), following slow goals
        self.roll = 0.0
        self.crouch = 0.0
        # Current goals, set by the activity.
        self.activity = "stand"
        self._until = 0.0
        self._goal_vel = np.zeros(2)
        self._goal_yaw: float | None = None
        self._turn_rate = 1.0
        self._accel = profile.accel
        self._waypoint: np.ndarray | None = None
        self._speed = 0.0
        self._goal_crouch = 0.0
        self._circle: tuple[np.ndarray, float, float] | None = None  # centre, radius, angular speed
        self._feint: list[tuple[float, float]] = []  # (time, yaw) turns still to do
        # The neck moves independently of the body's activity.
        self._goal_neck = 0.0
        self._goal_tilt = (0.0, 0.0)  # pitch, roll
        self._neck_until = 0.0
        self._neck_rate = 2.0
        self.history: list[str] = []

    # -- public ---------------------------------------------------------------------------------

    @property
    def state(self) -> PersonState:
        return PersonState(
            x=float(self.pos[0]),
            y=float(self.pos[1]),
            body_yaw=float(wrap_angle(self.body_yaw)),
            head_yaw=float(wrap_angle(self.body_yaw + self.neck)),
            crouch=float(self.crouch),
            head_pitch=float(self.pitch),
            head_roll=float(self.roll),
        )

    @property
    def velocity(self) -> np.ndarray:
        """World (vx, vy) of the body, m/s."""
        return self.vel.copy()

    @property
    def caution(self) -> float:
        """0 at the start of a cautious session, 1 once caution has worn off."""
        if self.profile.caution_time <= 0:
            return 1.0
        return float(min(1.0, self.t / self.profile.caution_time))

    def step(self, dt: float, avoid: tuple[np.ndarray, float] | None = None) -> PersonState:
        """Advance by dt seconds. `avoid` = (world xy, radius): walk away when closer than radius."""
        if self.t >= self._until:
            self._next_activity()
        self._update_goals()
        goal_vel = self._goal_vel
        if avoid is not None:
            away = self.pos - np.asarray(avoid[0], dtype=np.float64)[:2]
            d = float(np.hypot(*away))
            if d < avoid[1]:
                goal_vel = away / max(d, 1e-6) * 0.9
                self._goal_yaw = math.atan2(away[1], away[0])
                self._waypoint = None
        goal_vel = self._keep_inside(goal_vel)
        # Bounded acceleration towards the goal velocity.
        dv = goal_vel - self.vel
        n = float(np.hypot(*dv))
        max_dv = self._accel * dt
        if n > max_dv:
            dv *= max_dv / n
        self.vel += dv
        self.pos += self.vel * dt
        # Hard wall: never outside the limit (the goal velocity already steers away).
        for i in range(2):
            if abs(self.pos[i]) > self.limit:
                self.pos[i] = math.copysign(self.limit, self.pos[i])
                self.vel[i] = 0.0
        # Body facing.
        if self._goal_yaw is not None:
            err = float(wrap_angle(self._goal_yaw - self.body_yaw))
            self.body_yaw += float(np.clip(err, -self._turn_rate * dt, self._turn_rate * dt))
        self.body_yaw = float(wrap_angle(self.body_yaw))
        # Crouch: about 1 s to go fully down.
        self.crouch += float(np.clip(self._goal_crouch - self.crouch, -1.2 * dt, 1.2 * dt))
        # Neck.
        if self.t >= self._neck_until:
            self._next_neck()
        self.neck += float(np.clip(self._goal_neck - self.neck, -self._neck_rate * dt, self._neck_rate * dt))
        tilt_step = 0.4 * self._neck_rate * dt
        self.pitch += float(np.clip(self._goal_tilt[0] - self.pitch, -tilt_step, tilt_step))
        self.roll += float(np.clip(self._goal_tilt[1] - self.roll, -tilt_step, tilt_step))
        self.t += dt
        return self.state

    # -- activities -----------------------------------------------------------------------------

    def _choose(self) -> str:
        names = list(self.profile.weights)
        w = np.array([self.profile.weights[n] for n in names])
        c = self.caution
        for i, n in enumerate(names):
            if n in AGGRESSIVE:
                # None while cautious, then growing as the user gets bolder.
                w[i] *= 0.0 if c < 0.6 else (c - 0.6) / 0.4
        return names[int(self.rng.choice(len(names), p=w / w.sum()))]

    def _next_activity(self) -> None:
        rng = self.rng
        c = self.caution
        speed_scale = 0.5 + 0.5 * c
        a = self._choose()
        self.activity = a
        self.history.append(a)
        self._accel = self.profile.accel * speed_scale
        self._waypoint = None
        self._circle = None
        self._feint = []
        self._goal_vel = np.zeros(2)
        self._goal_yaw = None
        self._turn_rate = float(rng.uniform(*self.profile.turn_rate)) * speed_scale
        if self.crouch > 0.05 and a != "crouch":
            self._goal_crouch = 0.0
        if a == "stand":
            self._until = self.t + float(rng.uniform(0.8, 4.0))
        elif a == "walk":
            self._waypoint = self._sample_waypoint(1.0, 3.5)
            self._speed = float(rng.uniform(*self.profile.walk_speed)) * speed_scale
            self._until = self.t + 12.0  # ends earlier on arrival
        elif a == "turn":
            self._goal_yaw = self.body_yaw + float(rng.choice([-1, 1]) * rng.uniform(0.5, math.pi))
            self._until = self.t + float(rng.uniform(1.5, 3.5))
        elif a in ("sidestep", "backstep"):
            side = float(rng.choice([-1, 1]))
            yaw = self.body_yaw + (side * math.pi / 2 if a == "sidestep" else math.pi)
            speed = float(rng.uniform(0.3, 0.8)) * speed_scale
            self._goal_vel = speed * np.array([math.cos(yaw), math.sin(yaw)])
            self._until = self.t + float(rng.uniform(0.6, 2.0))
        elif a == "crouch":
            self._goal_crouch = float(rng.uniform(0.35, 1.0))
            self._until = self.t + float(rng.uniform(1.5, 4.0))
        elif a == "circle":
            # Walk an arc around a nearby point while facing its centre: the drone must orbit.
            r = float(rng.uniform(0.6, 1.5))
            centre = self.pos + r * np.array([math.cos(self.body_yaw), math.sin(self.body_yaw)])
            centre = np.clip(centre, -WAYPOINT_LIMIT, WAYPOINT_LIMIT)
            w = float(rng.choice([-1, 1]) * rng.uniform(0.3, 0.8)) * speed_scale
            self._circle = (centre, r, w)
            self._until = self.t + float(rng.uniform(3.0, 7.0))
        elif a == "quick_turn":
            self._goal_yaw = self.body_yaw + float(rng.choice([-1, 1]) * rng.uniform(math.pi / 2, math.pi))
            self._turn_rate = float(rng.uniform(4.0, 7.0))
            self._until = self.t + float(rng.uniform(0.8, 2.0))
        elif a == "dash":
            self._waypoint = self._sample_waypoint(1.5, 3.0)
            self._speed = float(rng.uniform(1.6, 2.4))
            self._accel = float(rng.uniform(3.0, 5.0))
            self._turn_rate = 4.0
            self._until = self.t + 4.0
        elif a == "feint":
            # Turn one way, then quickly the other: the drone commits to the wrong side.
            side = float(rng.choice([-1, 1]))
            amp = float(rng.uniform(0.7, 1.4))
            self._feint = [(self.t + 0.5, self.body_yaw - side * amp)]
            self._goal_yaw = self.body_yaw + side * amp
            self._turn_rate = float(rng.uniform(4.0, 6.0))
            self._until = self.t + float(rng.uniform(1.5, 2.5))

    def _update_goals(self) -> None:
        if self._waypoint is not None:
            d = self._waypoint - self.pos
            dist = float(np.hypot(*d))
            if dist < 0.15:
                self._waypoint = None
                self._goal_vel = np.zeros(2)
                self._until = min(self._until, self.t + 0.3)
            else:
                # Slow down on arrival; face where you walk.
                speed = min(self._speed, 0.8 * dist + 0.1)
                self._goal_vel = d / dist * speed
                self._goal_yaw = math.atan2(d[1], d[0])
        if self._circle is not None:
            centre, r, w = self._circle
            rel = self.pos - centre
            ang = math.atan2(rel[1], rel[0])
            tangent = np.array([-math.sin(ang), math.cos(ang)]) * (w * r)
            radial = (r - float(np.hypot(*rel))) * np.array([math.cos(ang), math.sin(ang)])
            self._goal_vel = tangent + radial
            self._goal_yaw = ang + math.pi  # face the centre
        if self._feint and self.t >= self._feint[0][0]:
            self._goal_yaw = self._feint.pop(0)[1]

    def _sample_waypoint(self, lo: float, hi: float) -> np.ndarray:
        for _ in range(20):
            ang = self.rng.uniform(-math.pi, math.pi)
            d = self.rng.uniform(lo, hi)
            p = self.pos + d * np.array([math.cos(ang), math.sin(ang)])
            if np.all(np.abs(p) <= WAYPOINT_LIMIT):
                return p
        return self.rng.uniform(-WAYPOINT_LIMIT * 0.5, WAYPOINT_LIMIT * 0.5, 2)

    def _keep_inside(self, goal_vel: np.ndarray) -> np.ndarray:
        """Near a wall, no velocity towards it: people stop before walls rather than bump them."""
        g = goal_vel.copy()
        soft = self.limit - 0.4
        for i in range(2):
            if abs(self.pos[i]) > soft and g[i] * self.pos[i] > 0:
                g[i] = -0.3 * math.copysign(1.0, self.pos[i])
        return g

    def _next_neck(self) -> None:
        rng = self.rng
        c = self.caution
        r = rng.random()
        if r < 0.45:
            self._goal_neck = 0.0
        elif r < 0.85:
            self._goal_neck = float(rng.uniform(-0.6, 0.6))
        else:
            self._goal_neck = float(rng.choice([-1, 1]) * rng.uniform(0.6, 1.3))  # looking over the shoulder
        self._neck_rate = float(rng.uniform(1.0, 3.5)) * (0.5 + 0.5 * c)
        self._neck_until = self.t + float(rng.uniform(0.7, 4.0))
        # Heads nod and tilt too; now and then a look down (at a phone, at the floor).
        pitch = float(rng.uniform(0.35, 0.6)) if rng.random() < 0.06 else float(np.clip(rng.normal(0.0, 0.12), -0.3, 0.3))
        self._goal_tilt = (pitch, float(np.clip(rng.normal(0.0, 0.07), -0.2, 0.2)))


def place_bystanders(
    rng: np.random.Generator,
    n: int,
    target_xy,
    drone_xy,
    *,
    min_gap: float = 1.2,
    limit: float = ROOM_LIMIT,
    behind: bool = False,
) -> list[tuple[float, float]]:
    """Random positions for n bystanders: farther from the drone than the target by min_gap, and
    at least 1 m from the target. Fewer are returned if the room cannot fit them. `behind` draws them
    within 30 degrees of the line from the drone through the target (in the camera's view at the start:
    a crowd behind the user) instead of anywhere in the room."""
    target_xy = np.asarray(target_xy, dtype=np.float64)
    drone_xy = np.asarray(drone_xy, dtype=np.float64)
    d_target = float(np.hypot(*(target_xy - drone_xy)))
    bearing = math.atan2(*(target_xy - drone_xy)[::-1])
    out: list[tuple[float, float]] = []
    for _ in range(n):
        for _ in range(200):
            if behind:
                a = bearing + rng.uniform(-math.radians(30.0), math.radians(30.0))
                r = d_target + rng.uniform(min_gap, min_gap + 3.0)
                p = drone_xy + r * np.array([math.cos(a), math.sin(a)])
                if np.any(np.abs(p) > limit):
                    continue
            else:
                p = rng.uniform(-limit, limit, 2)
            if np.hypot(*(p - drone_xy)) < d_target + min_gap or np.hypot(*(p - target_xy)) < 1.0:
                continue
            if any(np.hypot(p[0] - q[0], p[1] - q[1]) < 0.8 for q in out):
                continue
            out.append((float(p[0]), float(p[1])))
            break
    return out


def nearest_first(
    target: tuple[PersonLook, PersonState],
    others: list[tuple[PersonLook, PersonState]],
    camera_xy,
    *,
    margin: float = 0.3,
) -> tuple[tuple[PersonLook, PersonState], ...]:
    """People for a Snapshot: the target first, then only those farther than the target by `margin`
    (horizontal distance to the camera), in their given order (so each keeps its renderer slot and
    style). Guarantees the target is the nearest person."""
    cx, cy = float(camera_xy[0]), float(camera_xy[1])

    def dist(p: tuple[PersonLook, PersonState]) -> float:
        return math.hypot(p[1].x - cx, p[1].y - cy)

    d0 = dist(target)
    kept = [p for p in others if dist(p) > d0 + margin]
    return (target, *kept)
