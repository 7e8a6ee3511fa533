"""The world of a simulated vehicle process: a user and an autopilot-level drone in real time, and the
side channel that tells tests the truth.

A protocol class (ArduPilot, PX4, Bebop) owns the sockets and the autopilot's semantics (modes,
arming, timeouts) and turns what it receives into an autopilot-level target (ax, ay, vz, wz) in the
yaw frame, which `VehicleWorld.command` hands to the drone model of follower.sim.drone. The world adds
what a vehicle on a floor needs and the in-process simulation does not: motors that can be off, and
ground contact.

The side channel (`TruthServer`, a ZMQ REP socket) is how a hardware-in-the-loop test scores a flight
(the true drone state and the user's true head pose) and plays the pilot (an RC mode switch); it is not
part of any vehicle protocol.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from follower.core.jsonable import dumps
from follower.sim.drone import DroneParams
from follower.sim.flight import ScriptedUser, SimFlight
from follower.sim.person import sample_look
from follower.sim.state import PersonState

log = logging.getLogger(__name__)

PHYSICS_HZ = 120.0
# A process that did not run for this long was stopped (SIGSTOP, a debugger, a starved host): a
# simulator in lockstep, as ArduPilot SITL and PX4 SIH are, stands still meanwhile and continues from
# where it stood, its clock included. None of the world's loops sleeps anywhere near this long.
STALL_S = 0.3
COMMAND_LOG = 4096  # movement commands whose receive times the side channel keeps (2 min at 30 Hz)
GROUND_Z = 0.02  # m: at or below this the drone rests on the floor
FALL_RATE = -3.0  # m/s: motors off in the air (emergency): it drops
START = (-0.5, 0.0, 0.0, 0.0)  # x, y, z, yaw of the drone at boot: on the floor 1.5 m in front of the user


@dataclass(frozen=True)
class StillUser:
    """A user standing still at (x, y), facing `facing` (rad, world)."""

    x: float = 1.0
    y: float = 0.0
    facing: float = math.pi

    def state(self, t: float) -> PersonState:
        return PersonState(x=self.x, y=self.y, body_yaw=self.facing, head_yaw=self.facing)


class VehicleWorld:
    """A simulated user and an autopilot-level drone, advanced on the process's monotonic clock.

    World frame ENU-like (x, y on the floor, z up), as the rest of follower.sim. The default start puts
    the drone on the floor 1.5 m in front of the user, facing them.
    """

    def __init__(
        self,
        seed: int = 0,
        *,
        start: tuple[float, float, float, float] = START,
        on_ground: bool = True,
        params: DroneParams = DroneParams(),
        user=None,
        renderer=None,
        lockstep: bool = True,
    ):
        rng = np.random.default_rng(seed)
        look = sample_look(rng, headwear="none")
        x, y, z, yaw = start
        z = 0.0 if on_ground else z
        self.flight = SimFlight(renderer, look, user=user or ScriptedUser(), seed=seed, drone_params=params,
                                start=(x, y, z, yaw))
        self.motors = not on_ground
        self._command = np.zeros(4)
        self._command_time: float | None = None
        # (host monotonic time, message name, its fields) of each movement command received: the latency
        # benches and the HIL tests read every command from here instead of sampling the last one
        self.received_commands: collections.deque[tuple[float, str, dict]] = collections.deque(maxlen=COMMAND_LOG)
        self._t0 = time.monotonic()
        self.lockstep = lockstep
        self.stalled = 0.0  # s the world stood still while its process was stopped (lockstep)
        self._last_wall = self._t0
        self._closed = asyncio.Event()
        self.flight.advance_to(0.0)  # anchors the flight's time 0 at the world's time 0

    # -- time ----------------------------------------------------------------------------------

    def now(self) -> float:
        """Seconds the world has run since it started (the vehicle's boot time): in lockstep, a stop of the
        process is not counted."""
        wall = time.monotonic()
        if self.lockstep and wall - self._last_wall > STALL_S:
            self.stalled += wall - self._last_wall
        self._last_wall = wall
        return wall - self._t0 - self.stalled

    # -- inputs from the protocol -------------------------------------------------------------

    def command(self, u) -> None:
        """The autopilot-level target (ax, ay, vz, wz) in the yaw frame, SI; held until replaced.
        Non-finite targets are replaced by a hover, as an autopilot ignores garbage."""
        u = np.asarray(u, dtype=np.float64).reshape(4)
        self._command = u.copy() if np.all(np.isfinite(u)) else np.zeros(4)
        self._command_time = self.now()

    def received(self, name: str, fields: dict) -> None:
        """A protocol got a movement command (`name`, e.g. SET_ATTITUDE_TARGET, and its decoded `fields`):
        log it with its receive time on the host's monotonic clock, the clock the daemon's flight log
        and the camera's time code use."""
        self.received_commands.append((time.monotonic(), name, fields))

    @property
    def on_ground(self) -> bool:
        return float(self.flight.drone.state.position[2]) <= GROUND_Z

    # -- physics -------------------------------------------------------------------------------

    def step_to(self, t: float) -> None:
        """Advance the physics to world time t, one physics step at a time (ground contact each step)."""
        f = self.flight
        s = f.drone.state
        while s.t + f.physics_dt <= t + 1e-9:
            u = self._command.copy()
            if not self.motors:
                u = np.array([0.0, 0.0, FALL_RATE, 0.0])
            resting = self.on_ground and (not self.motors or u[2] <= 0.0)
            if resting:
                u[:] = 0.0
            f.command = u
            before = s.position.copy()
            f.advance_to(s.t + f.physics_dt)
            if resting:  # on the floor: no sliding, no spinning (the model's gusts act on a flying drone)
                s.position[:] = before
            if s.position[2] < 0.0 or resting:
                s.position[2] = 0.0
                s.velocity[:] = 0.0
                s.tilt[:] = 0.0
                s.wz = 0.0

    async def run(self) -> None:
        """Step the physics at PHYSICS_HZ in real time until close()."""
        period = 1.0 / PHYSICS_HZ
        while not self._closed.is_set():
            self.step_to(self.now())
            try:
                await asyncio.wait_for(self._closed.wait(), timeout=period)
            except asyncio.TimeoutError:
                pass

    def close(self) -> None:
        self._closed.set()

    # -- what tests see ------------------------------------------------------------------------

    def truth(self) -> dict:
        f = self.flight
        s = f.drone.state
        distance, azimuth, facing = f.errors()
        return {
            "t": float(s.t),
            "stalled": self.stalled,
            "position": [float(v) for v in s.position],
            "velocity": [float(v) for v in s.velocity],
            "yaw": float(s.yaw),
            "wz": float(s.wz),
            "tilt": [float(v) for v in s.tilt],
            "command": [float(v) for v in self._command],
            "command_time": self._command_time,
            "on_ground": self.on_ground,
            "motors": self.motors,
            "head_pose": [float(v) for v in f.truth()],
            "head_world": [float(v) for v in f.head_world()],
            "errors": {"distance": distance, "azimuth": azimuth, "facing": facing},
        }


class TruthServer:
    """The side channel: a ZMQ REP socket answering one JSON request per message.

    {"cmd": "truth"}                -> world.truth() merged with protocol.truth_extra()
    {"cmd": "pilot", "mode": NAME}  -> {"ok": bool, "message": str} from protocol.pilot(NAME)
    {"cmd": "fault", "target": "vehicle" | "camera", "fault": NAME, ...}
                                    -> {"ok": bool, "message": str} from target.inject(NAME, the request):
                                       fault injection for the hardware-in-the-loop tests
    {"cmd": "commands", "since": T} -> {"ok": true, "commands": [[t, name, fields], ...]}: the last movement
                                       commands received after T (optional), with their receive times on
                                       the host's CLOCK_MONOTONIC
    Anything else gets {"ok": false, "error": ...}; poll() never blocks and never raises.
    """

    def __init__(self, endpoint: str, world: VehicleWorld, protocol, camera=None):
        import zmq

        self._zmq = zmq
        self.world = world
        self.protocol = protocol
        self.targets = {"vehicle": protocol, "camera": camera}
        self.context = zmq.Context.instance()
        self.socket = self.context.socket(zmq.REP)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.MAXMSGSIZE, 65536)
        self.socket.bind(endpoint)

    def poll(self) -> None:
        zmq = self._zmq
        for _ in range(16):
            try:
                raw = self.socket.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            self.socket.send(dumps(self._answer(raw)))  # strict JSON: a NaN state is null

    def _answer(self, raw: bytes) -> dict:
        try:
            request = json.loads(raw)
            cmd = request.get("cmd") if isinstance(request, dict) else None
            if cmd == "truth":
                return {**self.world.truth(), **self.protocol.truth_extra()}
            if cmd == "commands":
                since = request.get("since", float("-inf"))
                if isinstance(since, bool) or not isinstance(since, (int, float)):
                    return {"ok": False, "error": "since: a number (host monotonic seconds)"}
                return {"ok": True, "commands": [list(c) for c in self.world.received_commands if c[0] > since]}
            if cmd == "pilot" and isinstance(request.get("mode"), str):
                ok, message = self.protocol.pilot(request["mode"])
                return {"ok": bool(ok), "message": str(message)}
            if cmd == "fault" and isinstance(request.get("fault"), str):
                target = self.targets.get(request.get("target"))
                if target is None or not hasattr(target, "inject"):
                    return {"ok": False, "error": f"no fault injection for target {request.get('target')!r}"}
                ok, message = target.inject(request["fault"], request)
                return {"ok": bool(ok), "message": str(message)}
            return {"ok": False, "error": "requests: truth, commands, pilot (mode), fault (target, fault)"}
        except Exception as exc:  # a test's bad request must not end the vehicle
            log.warning("truth request failed: %s", exc)
            return {"ok": False, "error": str(exc)}

    def close(self) -> None:
        self.socket.close()


async def serve_truth(endpoint: str, world: VehicleWorld, protocol, camera=None, rate_hz: float = 50.0) -> None:
    """Answer side-channel requests at `rate_hz` until cancelled."""
    server = TruthServer(endpoint, world, protocol, camera)
    try:
        while True:
            server.poll()
            await asyncio.sleep(1.0 / rate_hz)
    finally:
        server.close()


class TruthClient:
    """The test side of the side channel (a fresh REQ socket per request, so a timeout never wedges it)."""

    def __init__(self, endpoint: str, timeout: float = 2.0):
        self.endpoint = endpoint
        self.timeout = timeout

    def request(self, request: dict) -> dict:
        import zmq

        sock = zmq.Context.instance().socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVTIMEO, int(self.timeout * 1000))
        sock.connect(self.endpoint)
        try:
            sock.send_json(request)
            return sock.recv_json()
        except zmq.Again:
            raise TimeoutError(f"no answer from the vehicle's side channel {self.endpoint} in {self.timeout:g} s") from None
        finally:
            sock.close()

    def truth(self) -> dict:
        return self.request({"cmd": "truth"})

    def pilot(self, mode: str) -> dict:
        return self.request({"cmd": "pilot", "mode": mode})

    def fault(self, target: str, fault: str, **args) -> dict:
        return self.request({"cmd": "fault", "target": target, "fault": fault, **args})

    def commands(self, since: float | None = None) -> list[tuple[float, str, dict]]:
        """(host monotonic receive time, message name, fields) of the vehicle's last movement commands
        (those received after `since`, when given)."""
        request = {"cmd": "commands"} if since is None else {"cmd": "commands", "since": since}
        return [(float(t), str(name), dict(fields)) for t, name, fields in self.request(request)["commands"]]
