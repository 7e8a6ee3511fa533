"""An autopilot-level quadrotor, as a Parrot Bebop 2 behaves when commanded tilt, climb rate and yaw rate.

The Bebop's autopilot takes (pitch, roll) angles, a climb rate and a yaw rate. Controller C speaks
accelerations, so the command is turned into a tilt, tilt = atan(a / g) per axis of the yaw frame
(limited to the autopilot's maximum), and the vehicle follows:

    tilt'   = (tilt_cmd - tilt) / tau_tilt            first-order attitude response
    a_yaw   = g * tan(tilt) - drag * v_yaw + gust     horizontal acceleration in the yaw frame
    vz'     = (vz_cmd - vz) / tau_vz                  first-order climb-rate response
    wz'     = (wz_cmd - wz) / tau_wz                  first-order yaw-rate response

Commands take effect after a small latency (radio + autopilot). Gusts are an Ornstein-Uhlenbeck
acceleration (process noise). Optical-flow odometry is reported at about 5 Hz with a per-session
scale error and bias plus white noise, and held between updates, as /bebop/odom was; the true
velocity stays available for labels.

Pure numpy, one seeded rng: the same seed and the same commands give the same flight.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from follower.core.motion import acceleration_for, tilt_for
from follower.core.types import HOVER, Control, world_to_yaw, wrap_angle, yaw_to_world
from follower.sim.state import CameraState



@dataclass(frozen=True)
class DroneParams:
    """Defaults chosen to resemble a Bebop 2 indoors (no wind); all SI."""

    max_tilt: float = float(tilt_for(2.83))  # rad; the authors' code maps 2.83 m/s^2 to full tilt
    tau_tilt: float = 0.18  # s
    drag: float = 0.35  # 1/s, linear drag on the horizontal velocity
    latency: float = 0.10  # s from command to autopilot
    tau_vz: float = 0.30  # s
    vz_max: float = 1.0  # m/s
    tau_wz: float = 0.15  # s
    wz_max: float = 1.75  # rad/s; the authors' code scales yaw commands by 1.75 rad/s
    gust_std: float = 0.06  # m/s^2, stationary std of the horizontal disturbance (indoors: draughts, rotor wash)
    gust_time: float = 0.6  # s, correlation time of the disturbance
    yaw_noise: float = 0.03  # rad/s, std of a yaw-rate disturbance
    z_noise: float = 0.02  # m/s, std of a climb-rate disturbance
    odom_period: float = 0.2  # s (about 5 Hz)
    odom_jitter: float = 0.02  # s, std of the interval between odometry updates
    odom_noise: float = 0.05  # m/s, white noise per reading
    odom_bias: float = 0.03  # m/s, std of the per-session bias per axis
    odom_scale: float = 0.05  # std of the per-session scale error
    odom_lag: float = 0.05  # s, the flow estimate describes the velocity this long ago


@dataclass
class DroneState:
    """World-frame state; tilt is (forward, left) in the yaw frame."""

    t: float = 0.0
    position: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.2]))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # world vx, vy, vz
    yaw: float = 0.0
    wz: float = 0.0
    tilt: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def copy(self) -> "DroneState":
        return replace(self, position=self.position.copy(), velocity=self.velocity.copy(), tilt=self.tilt.copy())


class Drone:
    """Steps the vehicle with `step(control, dt)`; read `state`, `camera()`, `velocity_yaw()`, `odometry()`."""

    def __init__(
        self,
        rng: np.random.Generator,
        params: DroneParams = DroneParams(),
        *,
        position=(0.0, 0.0, 1.2),
        yaw: float = 0.0,
    ):
        self.p = params
        self.rng = rng
        self.state = DroneState(position=np.array(position, dtype=np.float64), yaw=float(yaw))
        self._gust = np.zeros(2)
        self._pending: deque[tuple[float, np.ndarray]] = deque()  # (time it takes effect, command)
        self._active = np.zeros(4)
        # The flow sensor's per-session errors.
        self._odom_bias = rng.normal(0.0, params.odom_bias, 2)
        self._odom_scale = 1.0 + rng.normal(0.0, params.odom_scale, 2)
        self._past_v: deque[tuple[float, np.ndarray]] = deque()  # recent (t, v_yaw) for the lag
        self._odom = np.zeros(2)
        self._odom_t = -math.inf
        self._next_odom = 0.0

    # -- readings -------------------------------------------------------------------------------

    def velocity_yaw(self) -> np.ndarray:
        """True horizontal velocity (vx, vy) in the yaw frame: what labels use."""
        return world_to_yaw(self.state.velocity[:2], self.state.yaw)

    def odometry(self) -> np.ndarray:
        """The latest optical-flow reading (vx, vy) in the yaw frame, held between updates."""
        return self._odom.copy()

    @property
    def odometry_time(self) -> float:
        """When the held odometry reading was produced (-inf before the first)."""
        return self._odom_t

    def camera(self) -> CameraState:
        p = self.state.position
        return CameraState(x=float(p[0]), y=float(p[1]), z=float(p[2]), yaw=float(self.state.yaw))

    # -- dynamics -------------------------------------------------------------------------------

    def step(self, control, dt: float) -> DroneState:
        """Send `control` = (ax, ay, vz, wz) (array or Control) and advance the vehicle by dt seconds."""
        p, s, rng = self.p, self.state, self.rng
        u = control.as_array() if isinstance(control, Control) else np.asarray(control, dtype=np.float64).reshape(4)
        if not np.all(np.isfinite(u)):
            u = HOVER.as_array()  # the autopilot ignores garbage and hovers
        self._pending.append((s.t + p.latency, u.copy()))
        while self._pending and self._pending[0][0] <= s.t + 1e-9:
            self._active = self._pending.popleft()[1]
        ax, ay, vz_cmd, wz_cmd = self._active

        # Attitude: commanded tilt per yaw-frame axis, limited, first-order response.
        tilt_cmd = np.clip(tilt_for([ax, ay]), -p.max_tilt, p.max_tilt)
        s.tilt += (tilt_cmd - s.tilt) * (1.0 - math.exp(-dt / p.tau_tilt))

        # Gust: exact discretisation of an Ornstein-Uhlenbeck process.
        phi = math.exp(-dt / p.gust_time)
        self._gust = phi * self._gust + p.gust_std * math.sqrt(1.0 - phi * phi) * rng.standard_normal(2)

        v_yaw = world_to_yaw(s.velocity[:2], s.yaw)
        a_yaw = acceleration_for(s.tilt) - p.drag * v_yaw + self._gust
        a_world = yaw_to_world(a_yaw, s.yaw)
        v_xy_old = s.velocity[:2].copy()
        s.velocity[:2] = v_xy_old + a_world * dt
        # Climb rate and yaw rate: first-order, limited, with a little noise.
        vz_cmd = float(np.clip(vz_cmd, -p.vz_max, p.vz_max))
        wz_cmd = float(np.clip(wz_cmd, -p.wz_max, p.wz_max))
        vz_old = s.velocity[2]
        s.velocity[2] = vz_old + (vz_cmd - vz_old) * (1.0 - math.exp(-dt / p.tau_vz)) + p.z_noise * math.sqrt(dt) * rng.standard_normal()
        wz_old = s.wz
        s.wz = wz_old + (wz_cmd - wz_old) * (1.0 - math.exp(-dt / p.tau_wz)) + p.yaw_noise * math.sqrt(dt) * rng.standard_normal()
        # Trapezoidal position and yaw update.
        s.position[:2] += 0.5 * (v_xy_old + s.velocity[:2]) * dt
        s.position[2] += 0.5 * (vz_old + s.velocity[2]) * dt
        s.yaw = float(wrap_angle(s.yaw + 0.5 * (wz_old + s.wz) * dt))
        s.t += dt
        self._update_odometry()
        return s

    def _update_odometry(self) -> None:
        p, s = self.p, self.state
        v = self.velocity_yaw()
        self._past_v.append((s.t, v))
        while len(self._past_v) > 1 and self._past_v[1][0] <= s.t - p.odom_lag + 1e-9:
            self._past_v.popleft()
        if s.t + 1e-9 >= self._next_odom:
            lagged = self._past_v[0][1]
            self._odom = self._odom_scale * lagged + self._odom_bias + self.rng.normal(0.0, p.odom_noise, 2)
            self._odom_t = s.t
            # Scheduled from the previous due time, not from this tick, so the mean rate stays 1/period.
            self._next_odom = max(self._next_odom, s.t - p.odom_period) + max(
                0.05, p.odom_period + p.odom_jitter * float(self.rng.standard_normal())
            )
