"""One class per autopilot flavour: how our SI commands become its setpoints, which mode is "ours", and
the steps of each operator action. Pure: messages are built, never sent; time is passed in.

ArduPilot Copter flies our commands in GUIDED_NOGPS with SET_ATTITUDE_TARGET (quaternion + thrust,
type_mask 7). Attitude targets are what our command already is (tilt from acceleration, climb rate,
yaw rate, as the paper's Bebop autopilot took them, and as our dynamics model flies), and
GUIDED_NOGPS needs neither GPS nor a position estimate, so it works indoors. ArduPilot takes body
rates all or none, so the yaw rate is flown as a yaw reference that integrates the commanded rate from
the measured yaw and never leads it by more than a limit. Thrust is a climb rate there: 0.5 holds
altitude, 1 climbs at WPNAV_SPEED_UP, 0 descends at WPNAV_SPEED_DN.

PX4 flies them in OFFBOARD with SET_POSITION_TARGET_LOCAL_NED velocity + yaw rate (type_mask 0x05C7):
its SET_ATTITUDE_TARGET thrust is raw thrust, not a climb rate. The velocity setpoint is the velocity
the command asks to reach within tau (v + a * tau), so its position controller reproduces the
commanded acceleration.

Mode names and numbers come from pymavlink's mavutil tables.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from follower.links.mavlink import frames
from follower.links.mavlink.codec import mavlink, mavutil

_NAN = float("nan")
_FAILED_RESULTS = (mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_UNSUPPORTED, mavlink.MAV_RESULT_FAILED)
_ACCEPTED_RESULTS = (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS)
_AIRBORNE_STATES = (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF, mavlink.MAV_LANDED_STATE_LANDING)


def result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry else f"RESULT({result})"


def command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry else f"CMD({command})"


@dataclass
class VehicleState:
    """What we know of the vehicle, as the link last heard it. NED, as MAVLink reports it."""

    target: tuple[int, int] = (1, 1)  # its (system, component)
    mode: str | None = None
    armed: bool | None = None
    landed_state: int | None = None
    yaw: float | None = None  # ATTITUDE, rad, clockwise from north
    position: np.ndarray | None = None  # LOCAL_POSITION_NED, m
    velocity: np.ndarray | None = None  # m/s
    params: dict[str, float] = field(default_factory=dict)  # PARAM_VALUE echoes
    acks: dict[int, tuple[int, float]] = field(default_factory=dict)  # command -> (result, our time)

    @property
    def airborne(self) -> bool | None:
        if self.landed_state in (None, mavlink.MAV_LANDED_STATE_UNDEFINED):
            return None
        return self.landed_state in _AIRBORNE_STATES

    @property
    def landed(self) -> bool:
        return self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND

    @property
    def height(self) -> float | None:
        """Up, m, from the local origin."""
        return None if self.position is None else -float(self.position[2])


# -- operator actions as sequences of steps -------------------------------------------------------


@dataclass
class Step:
    """One stage of an operator action. `command` (a MAVLink command or parameter request, given the
    attempt number) is sent every `retry` seconds until the vehicle acknowledges `command_id` as
    accepted; `stream` (a setpoint) on every poll; the step ends
    when `done(vehicle, seconds in the step)` holds, fails after `timeout` (an optional step then just
    moves on), and fails at once if the vehicle refuses `command_id`."""

    name: str
    done: Callable[[VehicleState, float], bool]
    command: Callable[[VehicleState, int], object] | None = None
    command_id: int | None = None
    stream: Callable[[VehicleState, float], object | None] | None = None
    retry: float = 0.5
    timeout: float = 3.0
    optional: bool = False


class Sequence:
    """Carries out an operator action's steps; `poll` is called by the link's run task (about 20 Hz)."""

    def __init__(self, action: str, steps: list[Step], now: float):
        self.action = action
        self.steps = steps
        self.state = "running"  # running | done | failed | cancelled
        self.message = f"{action}: {steps[0].name}"
        self._index = 0
        self._began = now
        self._attempts = 0
        self._tried = self._next_try = now

    @property
    def running(self) -> bool:
        return self.state == "running"

    @property
    def streaming(self) -> bool:
        """Whether the current step streams its own setpoints (the dead-man then stays out)."""
        return self.running and self.steps[self._index].stream is not None

    def cancel(self, why: str) -> None:
        if self.running:
            self.state, self.message = "cancelled", f"{self.action} cancelled: {why}"

    def poll(self, vehicle: VehicleState, now: float) -> tuple[list, list]:
        """(commands, setpoints) to send now."""
        commands, setpoints = [], []
        while self.running:
            step = self.steps[self._index]
            elapsed = now - self._began
            if step.done(vehicle, elapsed):
                self._advance(now, f"{step.name}: done")
                continue
            refusal = self._refusal(step, vehicle)
            if refusal or elapsed > step.timeout:
                why = refusal or f"not confirmed within {step.timeout:g} s{self._last_answer(step, vehicle)}"
                if step.optional:
                    self._advance(now, f"{step.name}: skipped ({why})")
                    continue
                self.state, self.message = "failed", f"{self.action} failed at '{step.name}': {why}"
                break
            if step.command is not None and now >= self._next_try and not self._acknowledged(step, vehicle):
                commands.append(step.command(vehicle, self._attempts))
                self._attempts += 1
                self._tried, self._next_try = now, now + step.retry
            if step.stream is not None:
                setpoint = step.stream(vehicle, now)
                if setpoint is not None:
                    setpoints.append(setpoint)
            self.message = f"{self.action}: {step.name}"
            break
        return commands, setpoints

    def _acknowledged(self, step: Step, vehicle: VehicleState) -> bool:
        """The vehicle accepted our last try: wait for the result rather than ask again."""
        ack = vehicle.acks.get(step.command_id) if step.command_id is not None else None
        return bool(ack and self._attempts and ack[1] >= self._tried and ack[0] in _ACCEPTED_RESULTS)

    def _refusal(self, step: Step, vehicle: VehicleState) -> str | None:
        ack = vehicle.acks.get(step.command_id) if step.command_id is not None else None
        if ack and ack[1] >= self._began and ack[0] in _FAILED_RESULTS:
            return f"the vehicle answered {command_name(step.command_id)} with {result_name(ack[0])}"
        return None

    def _last_answer(self, step: Step, vehicle: VehicleState) -> str:
        ack = vehicle.acks.get(step.command_id) if step.command_id is not None else None
        return f" (last answer: {result_name(ack[0])})" if ack and ack[1] >= self._began else ""

    def _advance(self, now: float, message: str) -> None:
        self._index += 1
        self._began, self._attempts, self._tried, self._next_try = now, 0, now, now
        if self._index >= len(self.steps):
            self.state, self.message = "done", f"{self.action} done ({message})"


# -- the flavours ---------------------------------------------------------------------------------


def _time_ms(now: float) -> int:
    return int(now * 1000.0) % (1 << 32)


def command_long(vehicle: VehicleState, command: int, attempt: int, *params: float):
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(*vehicle.target, command, min(attempt, 255), *p)


class Autopilot(ABC):
    name: str  # as config.autopilot spells it
    label: str  # as people write it
    mav_autopilot: int  # HEARTBEAT.autopilot
    our_mode: str

    def __init__(self, config):
        self.config = config

    def unsupported(self, heartbeat) -> str | None:
        """Why this vehicle cannot be flown by this class, or None."""
        return None

    def mode_name(self, heartbeat) -> str:
        return mavutil.mode_string_v10(heartbeat)

    def leave_our_mode(self) -> None:
        """The vehicle left our mode: forget per-flight references."""

    @abstractmethod
    def setpoint(self, u, vehicle: VehicleState, now: float):
        """The setpoint message for a fenced (ax, ay, vz, wz) command, or None if it cannot be built yet."""

    @abstractmethod
    def hover(self, vehicle: VehicleState, now: float):
        """The vehicle's own hover in our mode: level (or zero velocity), holding height and heading."""

    def missing(self, vehicle: VehicleState) -> str | None:
        """What the vehicle must still report before our setpoints can be built."""
        return None

    def arm(self, vehicle: VehicleState, now: float, on: bool) -> Sequence:
        step = self._arm_step(on)
        return Sequence(step.name, [step], now)

    @staticmethod
    def _arm_step(on: bool = True) -> Step:
        return Step(
            "arm" if on else "disarm",
            done=lambda v, _: v.armed is on,
            command=lambda v, k: command_long(v, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, k, 1.0 if on else 0.0),
            command_id=mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
        )

    def _mode_step(self, mode: str, main: int, sub: int = 0, stream=None) -> Step:
        return Step(
            f"switch to {mode}",
            done=lambda v, _: v.mode == mode,
            command=lambda v, k: command_long(
                v, mavlink.MAV_CMD_DO_SET_MODE, k, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub
            ),
            command_id=mavlink.MAV_CMD_DO_SET_MODE,
            stream=stream,
        )

    @abstractmethod
    def takeoff(self, vehicle: VehicleState, now: float) -> Sequence | str:
        """The steps from the floor to a hover at the configured height, or why not."""

    @abstractmethod
    def guided(self, vehicle: VehicleState, now: float) -> Sequence | str:
        """The steps into our mode, or why not."""

    @abstractmethod
    def land(self, vehicle: VehicleState, now: float) -> Sequence: ...


class _YawReference:
    """The yaw target (NED) that ArduPilot flies: it integrates the commanded yaw rate from the measured
    yaw and is held within `lead` of the measured yaw, so that a vehicle that cannot keep up (or a
    command that stopped) never leaves a target far away."""

    MAX_STEP = 0.25  # s: a longer gap between commands integrates only this much

    def __init__(self, lead: float):
        self.lead = lead
        self.value: float | None = None
        self._time: float | None = None

    def reset(self) -> None:
        self.value = self._time = None

    def advance(self, rate: float, measured: float, now: float) -> float:
        if self.value is None:
            self.value = measured
        else:
            dt = min(max(now - self._time, 0.0), self.MAX_STEP)
            self.value += rate * dt
        lead = frames.wrap(self.value - measured)
        if abs(lead) > self.lead:
            lead = math.copysign(self.lead, lead)
        self.value = frames.wrap(measured + lead)
        self._time = now
        return self.value


_COPTER_MODES = {name: number for number, name in mavutil.mode_mapping_acm.items()}


class ArduPilotCopter(Autopilot):
    name = "ardupilot"
    label = "ArduPilot"
    mav_autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    our_mode = "GUIDED_NOGPS"

    def __init__(self, config):
        super().__init__(config)
        self.max_tilt = math.radians(config.max_tilt_deg)
        self.yaw = _YawReference(math.radians(config.yaw_lead_deg))

    def unsupported(self, heartbeat) -> str | None:
        if mavutil.mode_mapping_bynumber(heartbeat.type) is not mavutil.mode_mapping_acm:
            entry = mavlink.enums["MAV_TYPE"].get(heartbeat.type)
            kind = entry.name.removeprefix("MAV_TYPE_") if entry else str(heartbeat.type)
            return f"ArduPilot vehicle type {kind} is not a copter"
        return None

    def leave_our_mode(self) -> None:
        self.yaw.reset()

    def missing(self, vehicle: VehicleState) -> str | None:
        return "no ATTITUDE from the vehicle yet" if vehicle.yaw is None else None

    def thrust(self, climb: float) -> float:
        """ArduPilot's climb-rate thrust: 0.5 holds altitude."""
        speed = self.config.wpnav_speed_up if climb >= 0.0 else self.config.wpnav_speed_dn
        return min(1.0, max(0.0, 0.5 + climb / (2.0 * speed)))

    def _attitude_target(self, vehicle: VehicleState, now: float, roll: float, pitch: float, yaw_rate: float,
                         climb: float):
        if vehicle.yaw is None:
            return None
        yaw = self.yaw.advance(yaw_rate, vehicle.yaw, now)
        return mavlink.MAVLink_set_attitude_target_message(
            _time_ms(now), *vehicle.target,
            7,  # ignore the body rates: use the quaternion and the thrust
            frames.quaternion_from_euler(roll, pitch, yaw), 0.0, 0.0, 0.0, self.thrust(climb),
        )  # fmt: skip

    def setpoint(self, u, vehicle: VehicleState, now: float):
        ax, ay, vz, wz = (float(v) for v in u)
        roll, pitch = frames.tilt_from_acceleration(ax, ay, self.max_tilt)
        return self._attitude_target(vehicle, now, roll, pitch, -wz, vz)

    def hover(self, vehicle: VehicleState, now: float):
        return self._attitude_target(vehicle, now, 0.0, 0.0, 0.0, 0.0)

    def guided(self, vehicle: VehicleState, now: float) -> Sequence | str:
        self.yaw.reset()
        return Sequence("guided", [self._mode_step(self.our_mode, _COPTER_MODES[self.our_mode])], now)

    def takeoff(self, vehicle: VehicleState, now: float) -> Sequence | str:
        if vehicle.height is None or vehicle.yaw is None:
            return "takeoff needs LOCAL_POSITION_NED and ATTITUDE to climb to a height: none yet (no EKF origin?)"
        ground = vehicle.height
        altitude, climb = self.config.takeoff_altitude_m, self.config.takeoff_climb_mps
        self.yaw.reset()
        steps = [
            self._mode_step(self.our_mode, _COPTER_MODES[self.our_mode]),
            self._arm_step(),
            Step(
                f"climb to {altitude:g} m",
                done=lambda v, _: v.height is not None and v.height - ground >= altitude,
                stream=lambda v, t: self._attitude_target(v, t, 0.0, 0.0, 0.0, climb),
                timeout=3.0 * altitude / climb + 5.0,
            ),
        ]
        return Sequence("takeoff", steps, now)

    def land(self, vehicle: VehicleState, now: float) -> Sequence:
        step = self._mode_step("LAND", _COPTER_MODES["LAND"])
        step.timeout = 5.0
        return Sequence("land", [step], now)


class PX4(Autopilot):
    name = "px4"
    label = "PX4"
    mav_autopilot = mavlink.MAV_AUTOPILOT_PX4
    our_mode = "OFFBOARD"
    VELOCITY_AND_YAW_RATE = 0x05C7  # ignore position, acceleration and yaw
    PRIMING = 1.0  # s of setpoints before OFFBOARD is requested (PX4 refuses it otherwise)

    def __init__(self, config):
        super().__init__(config)
        self.blind_hovers = 0  # commands flown as hover because velocity or yaw was not known yet

    def _velocity_target(self, vehicle: VehicleState, now: float, velocity_ned, yaw_rate: float):
        return mavlink.MAVLink_set_position_target_local_ned_message(
            _time_ms(now), *vehicle.target, mavlink.MAV_FRAME_LOCAL_NED, self.VELOCITY_AND_YAW_RATE,
            0.0, 0.0, 0.0, *(float(v) for v in velocity_ned), 0.0, 0.0, 0.0, 0.0, yaw_rate,
        )  # fmt: skip

    def setpoint(self, u, vehicle: VehicleState, now: float):
        ax, ay, vz, wz = (float(v) for v in u)
        if vehicle.velocity is None or vehicle.yaw is None:
            self.blind_hovers += 1
            return self.hover(vehicle, now)
        velocity, yaw = frames.ned_to_enu(vehicle.velocity), frames.yaw_ned_to_enu(vehicle.yaw)
        target = frames.velocity_target_ned(velocity, (ax, ay), yaw, self.config.velocity_tau_s, vz)
        return self._velocity_target(vehicle, now, target, -wz)

    def hover(self, vehicle: VehicleState, now: float):
        return self._velocity_target(vehicle, now, (0.0, 0.0, 0.0), 0.0)

    def guided(self, vehicle: VehicleState, now: float) -> Sequence | str:
        if vehicle.airborne is not True:
            return "take off first: PX4 left in OFFBOARD on the ground refuses to arm"
        _, main, sub = mavutil.px4_map[self.our_mode]
        steps = [
            Step(
                f"stream hover setpoints for {self.PRIMING:g} s",
                done=lambda v, elapsed: elapsed >= self.PRIMING,
                stream=self.hover,
            ),
            self._mode_step(self.our_mode, main, sub, stream=self.hover),
        ]
        return Sequence("guided", steps, now)

    def takeoff(self, vehicle: VehicleState, now: float) -> Sequence | str:
        altitude = self.config.takeoff_altitude_m
        name = "MIS_TAKEOFF_ALT"
        steps = [
            Step(
                f"set {name} = {altitude:g} m",
                done=lambda v, _: abs(v.params.get(name, _NAN) - altitude) < 1e-3,
                command=lambda v, k: mavlink.MAVLink_param_set_message(
                    *v.target, name.encode(), altitude, mavlink.MAV_PARAM_TYPE_REAL32
                ),
                timeout=2.0,
                optional=True,  # PX4 then climbs to its own MIS_TAKEOFF_ALT
            ),
            self._arm_step(),
            Step(
                "take off",
                done=lambda v, _: v.airborne is True and v.mode == "LOITER",
                command=lambda v, k: command_long(v, mavlink.MAV_CMD_NAV_TAKEOFF, k, 0.0, 0.0, 0.0, *[_NAN] * 4),
                command_id=mavlink.MAV_CMD_NAV_TAKEOFF,
                retry=1.0,
                timeout=20.0,
            ),
        ]
        return Sequence("takeoff", steps, now)

    def land(self, vehicle: VehicleState, now: float) -> Sequence:
        step = Step(
            "land",
            done=lambda v, _: v.mode == "LAND" or v.landed,
            command=lambda v, k: command_long(v, mavlink.MAV_CMD_NAV_LAND, k, 0.0, 0.0, 0.0, _NAN, _NAN, _NAN, _NAN),
            command_id=mavlink.MAV_CMD_NAV_LAND,
            timeout=5.0,
        )
        return Sequence("land", [step], now)


FLAVOURS = {cls.mav_autopilot: cls for cls in (ArduPilotCopter, PX4)}
