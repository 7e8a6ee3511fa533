"""Synthetic data acquisition: sessions of a user and a drone flown by C_acq, recorded at 30 Hz.

Per frame: motion -> Snapshot -> renderer -> transmission artifacts -> record
(image, pose = relative_pose, odom = the drone's held optical-flow reading, velocity = true yaw-frame
velocity, t); then C_acq flies the drone one tick. Labels are controller C on (pose, true velocity)
with delay 0, computed per session from the stored float32 values so that they match exactly.

Sessions are independent: session i draws only from SeedSequence([seed, i]), so a session's
bytes depend on (seed, i, minutes) and not on which worker made it or how many there were. Workers
each own one renderer (a GL context per process); results are written in session order.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import queue
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from follower.core.camera import project
from follower.core.controller import control
from follower.core.types import IMAGE_SHAPE
from follower.dataset import SIM_GENERATOR, Session, write_dataset
from follower.sim.artifacts import KINDS, Artifacts
from follower.sim.person import HEADWEAR, TARGET
from follower.sim.state import projected_radius_px, relative_pose
from follower.sim.world import AcqParams, Conditions, World

# Standoff distances acquisition may be asked for, m: nearer than 0.8 m the drone's keep-out and back-off
# leave no room, and farther than 3.5 m the rooms do not allow.
STANDOFF_LIMITS = (0.8, 3.5)
MAX_LOOK_AWAY = 30.0  # look-away spells per minute (each lasts 1.5-4 s)

GENERATOR = SIM_GENERATOR
# 2: richer people (head and build, hair styles, patterns, accessories, head tilt); 3: the drone is flown
# around the user, never through their head (follower.sim.world.go_around)
GENERATOR_VERSION = 3
FPS = 30.0
MAX_PEOPLE = 4
ACTIVITIES = list(TARGET.weights)  # the user's activities, in the order frame_activity indexes them
# Per-frame annotations are stored as HDF5 attributes, which hold at most 64 kB each: 30 min of uint8.
MAX_MINUTES = 30.0


@dataclass(frozen=True)
class AcquireConfig:
    users: int = 15
    minutes: float = 3.0
    seed: int = 0
    test_sessions: int = 3
    supersample: int = 2
    standoff: tuple[float, float] = AcqParams.distance  # m, range of the acquisition's standoff distance
    look_away: float = AcqParams.look_away  # look-away spells per minute (follower.sim.world.AcqParams)
    conditions: Conditions = Conditions()  # bystanders and darkness (follower.sim.world.Conditions)

    def __post_init__(self):
        if self.users < 1 or not (0 < self.minutes <= MAX_MINUTES) or self.supersample < 1:
            raise ValueError(
                f"users and supersample must be >= 1 and minutes in (0, {MAX_MINUTES}], got users={self.users}, "
                f"minutes={self.minutes}, supersample={self.supersample}"
            )
        lo, hi = self.standoff
        if not (STANDOFF_LIMITS[0] <= lo < hi <= STANDOFF_LIMITS[1]):
            raise ValueError(f"standoff must be two distances MIN < MAX within {STANDOFF_LIMITS} m, got {lo:g} {hi:g}")
        if not (0 <= self.look_away <= MAX_LOOK_AWAY):
            raise ValueError(f"look_away must be in [0, {MAX_LOOK_AWAY}] spells per minute, got {self.look_away:g}")

    @property
    def frames(self) -> int:
        return max(1, int(round(self.minutes * 60.0 * FPS)))


def acquisition_params(config: AcquireConfig) -> AcqParams:
    """C_acq's parameters for `config`: its standoff range and look-away rate; a standoff range that
    reaches nearer than the default back-off distance backs off nearer too."""
    lo = float(config.standoff[0])
    return replace(AcqParams(), distance=tuple(config.standoff), look_away=float(config.look_away),
                   min_distance=min(AcqParams.min_distance, lo - 0.1))


def session_name(index: int) -> str:
    return f"session_{index:02d}"


def session_seed(seed: int, index: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed), int(index)])


def default_renderer(supersample: int = 2):
    """The MuJoCo renderer (imported here so that motion-only users never load MuJoCo)."""
    from follower.sim.render import Renderer

    return Renderer(width=IMAGE_SHAPE[1], height=IMAGE_SHAPE[0], max_people=MAX_PEOPLE, supersample=supersample)


def _head_visible(pose_xyz: np.ndarray) -> bool:
    uv = project(pose_xyz)
    if uv is None:
        return False
    r = projected_radius_px(float(pose_xyz[0]))
    return -r < uv[0] < IMAGE_SHAPE[1] + r and -r < uv[1] < IMAGE_SHAPE[0] + r


def record_session(
    index: int,
    config: AcquireConfig,
    renderer,
    progress: Callable[[int], None] | None = None,
) -> Session:
    """Simulate and render one session. `progress(n)` is called with frame counts as they are done."""
    ss = session_seed(config.seed, index)
    # Headwear cycles with the session index so that every kind is well represented. Users are
    # cautious early in a session; in sessions shorter than 3 min that phase shrinks in proportion,
    # so short sessions keep the share of bold and aggressive motion of long ones.
    caution = TARGET.caution_time * min(1.0, config.minutes / 3.0)
    world = World(ss, headwear=HEADWEAR[index % len(HEADWEAR)], caution_time=caution,
                  acquisition=acquisition_params(config), conditions=config.conditions)
    renderer.new_session(world.looks, np.random.default_rng(world.render_seed))
    artifacts = Artifacts(np.random.default_rng(world.artifact_seed))
    n = config.frames
    dt = 1.0 / FPS
    image = np.empty((n, *IMAGE_SHAPE), dtype=np.uint8)
    pose = np.empty((n, 4), dtype=np.float32)
    odom = np.empty((n, 2), dtype=np.float32)
    velocity = np.empty((n, 2), dtype=np.float32)
    t = np.arange(n, dtype=np.float64) * dt
    frame_lights = np.empty(n, dtype=np.uint8)
    frame_artifact = np.empty(n, dtype=np.uint8)
    frame_people = np.empty(n, dtype=np.uint8)  # people drawn
    frame_crowd = np.empty(n, dtype=np.uint8)  # bystanders whose head is in view
    frame_crouch = np.empty(n, dtype=np.uint8)  # the user's crouch, percent
    frame_activity = np.empty(n, dtype=np.uint8)  # index into ACTIVITIES
    distance = np.empty(n, dtype=np.float32)
    done = 0
    for k in range(n):
        snap = world.snapshot()
        p = world.pose()
        img, kind = artifacts.apply(renderer.render(snap))
        image[k] = img
        pose[k] = p
        odom[k] = world.drone.odometry()
        velocity[k] = world.drone.velocity_yaw()
        distance[k] = math.hypot(p[0], p[1])
        frame_lights[k] = world.lights.code
        frame_artifact[k] = kind
        frame_people[k] = len(snap.people)
        frame_crouch[k] = round(100 * snap.people[0][1].crouch)
        frame_activity[k] = ACTIVITIES.index(world.person.activity)
        frame_crowd[k] = sum(
            _head_visible(relative_pose(look, st, snap.camera)[:3]) for look, st in snap.people[1:]
        )
        world.step(world.acq_control(dt), dt)
        if progress is not None and (k + 1) % 30 == 0:
            progress(k + 1 - done)
            done = k + 1
    if progress is not None and n > done:
        progress(n - done)
    labels = control(pose.astype(np.float64), velocity.astype(np.float64)).astype(np.float32)
    look = world.look
    activities = Counter(world.person.history)
    attrs = {
        "index": index,
        "seed": int(config.seed),
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "fps": FPS,
        "user_height": look.height,
        "user_width": look.width,
        "headwear": look.headwear,
        "skin": list(look.skin),
        "hair": list(look.hair),
        "shirt": list(look.shirt),
        "trousers": list(look.trousers),
        "bystanders": len(world.bystanders),
        "activities": dict(sorted(activities.items())),
        "dark_fraction": float(np.mean(frame_lights & 16 > 0)),
        "artifact_fraction": float(np.mean(frame_artifact > 0)),
        "artifact_kinds": json.dumps(KINDS),
        "lighting_bits": "1,2: overhead lights on; 4,8: spots on; 16: dark spell",
        # Per-frame annotations (small arrays; HDF5 attributes hold up to 64 kB each).
        "frame_lights": frame_lights,
        "frame_artifact": frame_artifact,
        "frame_people": frame_people,
        "frame_crowd": frame_crowd,
        "frame_crouch": frame_crouch,
        "frame_activity": frame_activity,
        "activity_names": json.dumps(ACTIVITIES),
    }
    return Session(
        name=session_name(index),
        image=image,
        pose=pose,
        odom=odom,
        velocity=velocity,
        control=labels,
        t=t,
        attrs=attrs,
    )


def code_digest() -> str:
    """SHA-256 over the simulator's sources: which world and renderer made a file (provenance)."""
    import hashlib

    h = hashlib.sha256()
    here = Path(__file__).parent
    for name in ("state.py", "person.py", "drone.py", "world.py", "artifacts.py", "scene.py", "render.py", "acquire.py"):
        f = here / name
        h.update(name.encode() + b"\0" + (f.read_bytes() if f.exists() else b"") + b"\0")
    return h.hexdigest()


def default_test_sessions(config: AcquireConfig) -> list[str]:
    """The default test sessions: `test_sessions` whole sessions drawn from the seed (never all)."""
    n = min(config.test_sessions, max(0, config.users - 2))
    rng = np.random.default_rng(np.random.SeedSequence([int(config.seed), 7_357]))
    chosen = sorted(int(i) for i in rng.choice(config.users, size=n, replace=False)) if n else []
    return [session_name(i) for i in chosen]


# --- workers --------------------------------------------------------------------------------------

_W: dict = {}


class WorkerError(RuntimeError):
    """A worker process failed (renderer start-up, a crash, a stall)."""


def _worker_init(config: AcquireConfig, progress_q, renderer_factory) -> None:
    # The parent handles Ctrl-C and terminates the pool; workers must not die half-way on their own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _W["config"] = config
    _W["q"] = progress_q
    try:
        _W["renderer"] = renderer_factory(config.supersample)
    except Exception as exc:  # noqa: BLE001 - reported with the first task, not by a respawn loop
        # An initializer that raises makes Pool respawn workers forever; fail the task instead.
        _W["error"] = f"renderer failed to start in a worker: {type(exc).__name__}: {exc}"


def _worker_session(index: int) -> Session:
    if "error" in _W:
        raise WorkerError(_W["error"])
    q = _W["q"]
    return record_session(index, _W["config"], _W["renderer"], progress=q.put)


def iter_sessions(
    config: AcquireConfig,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
    renderer_factory: Callable = default_renderer,
    stall_timeout: float = 120.0,
) -> Iterator[Session]:
    """Sessions 0..users-1 in order, made by `workers` processes (1: in this process)."""
    if workers <= 1:
        renderer = renderer_factory(config.supersample)
        try:
            for i in range(config.users):
                yield record_session(i, config, renderer, progress=progress)
        finally:
            renderer.close()
        return
    ctx = mp.get_context("spawn")  # a fresh process per worker: no GL state inherited through fork
    q = ctx.Queue()
    stop = threading.Event()

    last = [time.monotonic()]

    def pump() -> None:
        while not stop.is_set():
            try:
                k = q.get(timeout=0.2)
            except queue.Empty:
                continue
            except (EOFError, OSError):
                return
            last[0] = time.monotonic()
            if progress is not None:
                progress(k)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    pool = ctx.Pool(min(workers, config.users), initializer=_worker_init, initargs=(config, q, renderer_factory))
    try:
        # chunksize 1 and ordered: sessions come back in order however long each took.
        results = pool.imap(_worker_session, range(config.users), chunksize=1)
        for _ in range(config.users):
            while True:
                try:
                    yield results.next(timeout=1.0)
                    break
                except mp.TimeoutError:
                    # Workers report every 30 frames; a killed worker's task is lost by Pool and
                    # would otherwise be waited for forever.
                    if time.monotonic() - last[0] > stall_timeout:
                        raise WorkerError(f"no progress from the workers for {stall_timeout:.0f} s (one died?)") from None
        pool.close()
        pool.join()
    finally:
        pool.terminate()
        stop.set()
        reader.join(timeout=2.0)


def acquire(
    out: str | Path,
    config: AcquireConfig,
    workers: int = 2,
    show_progress: bool = True,
    renderer_factory: Callable = default_renderer,
) -> Path:
    """Generate the dataset into `out` atomically (a complete file or none)."""
    out = Path(out)
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=config.users * config.frames, unit="frame", desc=f"acquire {out.name}", smoothing=0.05)
    attrs = {
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "seed": int(config.seed),
        "users": int(config.users),
        "minutes": float(config.minutes),
        "fps": FPS,
        "supersample": int(config.supersample),
        "standoff": json.dumps(list(map(float, config.standoff))),
        "look_away": float(config.look_away),
        "conditions": json.dumps(asdict(config.conditions)),
        "code_sha256": code_digest(),
        "test_sessions": json.dumps(default_test_sessions(config)),
        "split": "test: whole sessions in test_sessions; validation: follower.dataset.split "
        "(val_mode='frames' draws 13k random training frames as the paper did; 'sessions' holds out users)",
    }
    try:
        return write_dataset(out, iter_sessions(config, workers, bar.update if bar else None, renderer_factory), attrs)
    finally:
        if bar is not None:
            bar.close()
