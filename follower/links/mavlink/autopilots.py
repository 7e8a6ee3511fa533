"""One class per autopilot flavour: how our SI commands become its setpoints, which mode is "ours", and
the steps of each operator action. Pure: messages are built, never sent; time is passed in.

ArduPilot Copter flies our commands in GUIDED_NOGPS with SET_ATTITUDE_TARGET (quaternion + thrust,
type_mask 7). Attitude targets are what our command already is (tilt from acceleration, climb rate,
yaw rate, as the paper's Bebop autopilot took them, and as our dynamics model flies), and
GUIDED_NOGPS needs neither GPS nor a position estimate, so it works indoors. ArduPilot takes body
rates all or none, so the yaw rate is flown as a yaw reference that integrates the commanded rate from
the measured yaw and never leads it by more than a limit. Thrust is a climb rate there: 0.5 holds
altitude, 1 climbs at WPNAV_SPEED_UP, 0 descends at WPNAV_SPEED_DN.

PX4 flies them in OFFBOARD with SET_POSITION_TARGET_LOCAL_NED velocity + acceleration + yaw rate
(type_mask 0x0507): its SET_ATTITUDE_TARGET thrust is raw thrust, not a climb rate. The acceleration is
PX4's feed-forward, and the velocity follows a reference that integrates the commanded acceleration from
the measured velocity, so PX4's velocity loop only corrects what the feed-forward misses. A velocity
setpoint alone (v + a * tau) was flown at 0.34-0.49 of the commanded acceleration by PX4 SIH.

What the vehicle does when our link dies is its own failsafe; `link_loss_hazard` reads it from its
parameters (read at connect) and says why engaging would be unsafe: the vehicle would land, fall or fly
on instead of holding where it is.

Mode names and numbers come from pymavlink's mavutil tables.
"""

from __future__ import annotations

import math
import struct
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from follower.core.io import Battery, VehicleMessage
from follower.core.types import Control, yaw_to_world
from follower.links.mavlink import frames
from follower.links.mavlink.codec import mavlink, mavutil

_NAN = float("nan")
_FAILED_RESULTS = (mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_UNSUPPORTED, mavlink.MAV_RESULT_FAILED)
_ACCEPTED_RESULTS = (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS)
_AIRBORNE_STATES = (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF, mavlink.MAV_LANDED_STATE_LANDING)
MESSAGES_KEPT = 10  # the vehicle's last STATUSTEXTs in status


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
    messages: deque[VehicleMessage] = field(default_factory=lambda: deque(maxlen=MESSAGES_KEPT))  # STATUSTEXT
    battery: Battery | None = None
    rc_receiver: bool | None = None  # SYS_STATUS: an RC receiver present and healthy (a pilot can take over)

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

    def said_since(self, since: float) -> str:
        """What the vehicle said (STATUSTEXT) since `since`, for a refusal's message; '' if nothing."""
        texts = [m.text for m in self.messages if m.time >= since]
        return "; ".join(dict.fromkeys(texts))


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


SAID_BEFORE = 0.2  # s: a STATUSTEXT this long before our try may already be its answer (ArduPilot's arm checks)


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
            said = vehicle.said_since(self._tried - SAID_BEFORE)
            return f"the vehicle answered {command_name(step.command_id)} with {result_name(ack[0])}" + (
                f' ("{said}")' if said else "")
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
    # Parameters read at connect (PARAM_REQUEST_READ): what the vehicle does when our link dies, and what
    # our setpoints mean to it.
    PARAMS: tuple[str, ...] = ()

    def __init__(self, config):
        self.config = config

    def param_value(self, message) -> float:
        """A PARAM_VALUE's value (ArduPilot casts integers to the float; PX4 sends their bytes)."""
        return float(message.param_value)

    def link_loss_hazard(self, vehicle: VehicleState) -> str | None:
        """Why engaging is unsafe because of what the vehicle does when our setpoints stop; None if it
        holds where it is."""
        return None

    def unread_params(self, vehicle: VehicleState) -> list[str]:
        return [name for name in self.PARAMS if name not in vehicle.params]

    def unsupported(self, heartbeat) -> str | None:
        """Why this vehicle cannot be flown by this class, or None."""
        return None

    def mode_name(self, heartbeat) -> str:
        return mavutil.mode_string_v10(heartbeat)

    def leave_our_mode(self) -> None:
        """The vehicle left our mode: forget per-flight references."""

    @abstractmethod
    def setpoint(self, control: Control, vehicle: VehicleState, now: float):
        """The setpoint message for a fenced command, or None if it cannot be built yet."""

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
    PARAMS = ("GUID_TIMEOUT", "FS_GCS_ENABLE", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN")
    MAX_GUID_TIMEOUT = 3.0  # s: ArduCopter's default; longer, and a dead daemon's last tilt is flown longer
    # FS_GCS_ENABLE: what it does when its ground station (that may be us) falls silent.
    GCS_FAILSAFES = {1: "returns to launch", 2: "returns to launch or continues a mission", 3: "returns (SmartRTL)",
                     4: "returns (SmartRTL) or lands", 5: "lands", 6: "flies its landing sequence or returns",
                     7: "brakes or lands"}
    LANDING_FAILSAFES = (5, 7)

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
        if vehicle.yaw is None:
            return "no ATTITUDE from the vehicle yet"
        if self.speeds(vehicle) is None:
            return "WPNAV_SPEED_UP and WPNAV_SPEED_DN not read from the vehicle yet"
        return None

    def link_loss_hazard(self, vehicle: VehicleState) -> str | None:
        p = vehicle.params
        timeout, failsafe = p.get("GUID_TIMEOUT"), p.get("FS_GCS_ENABLE")
        if timeout is None or failsafe is None:
            return "GUID_TIMEOUT and FS_GCS_ENABLE not read from the vehicle yet"
        if timeout > self.MAX_GUID_TIMEOUT:
            return (f"GUID_TIMEOUT = {timeout:g} s: a dead link leaves the last tilt flown that long "
                    f"(set at most {self.MAX_GUID_TIMEOUT:g})")
        if timeout * 1000.0 <= self.config.deadman_ms:
            return f"GUID_TIMEOUT = {timeout:g} s is not longer than link.deadman_ms = {self.config.deadman_ms:g}"
        action = int(failsafe)
        if action and not (action in self.LANDING_FAILSAFES and self.config.link_loss_landing_ok):
            what = self.GCS_FAILSAFES.get(action, f"acts ({action})")
            return f"FS_GCS_ENABLE = {action}: when its ground station falls silent the copter {what}; set 0"
        return None

    @staticmethod
    def speeds(vehicle: VehicleState) -> tuple[float, float] | None:
        """WPNAV_SPEED_UP and _DN in m/s (the parameters are in cm/s), once read."""
        up, down = vehicle.params.get("WPNAV_SPEED_UP"), vehicle.params.get("WPNAV_SPEED_DN")
        if up is None or down is None or not (up > 0.0 and down > 0.0):
            return None
        return up / 100.0, down / 100.0

    @staticmethod
    def thrust(climb: float, speeds: tuple[float, float]) -> float:
        """ArduPilot's climb-rate thrust: 0.5 holds altitude, 1 climbs at WPNAV_SPEED_UP, 0 descends at _DN."""
        speed = speeds[0] if climb >= 0.0 else speeds[1]
        return min(1.0, max(0.0, 0.5 + climb / (2.0 * speed)))

    def _attitude_target(self, vehicle: VehicleState, now: float, roll: float, pitch: float, yaw_rate: float,
                         climb: float):
        speeds = self.speeds(vehicle)
        if vehicle.yaw is None or speeds is None:
            return None
        yaw = self.yaw.advance(yaw_rate, vehicle.yaw, now)
        return mavlink.MAVLink_set_attitude_target_message(
            _time_ms(now), *vehicle.target,
            7,  # ignore the body rates: use the quaternion and the thrust
            frames.quaternion_from_euler(roll, pitch, yaw), 0.0, 0.0, 0.0, self.thrust(climb, speeds),
        )  # fmt: skip

    def setpoint(self, control: Control, vehicle: VehicleState, now: float):
        roll, pitch = frames.tilt_from_acceleration(control.ax_mps2, control.ay_mps2, self.max_tilt)
        return self._attitude_target(vehicle, now, roll, pitch, -control.wz_radps, control.vz_mps)

    def hover(self, vehicle: VehicleState, now: float):
        return self._attitude_target(vehicle, now, 0.0, 0.0, 0.0, 0.0)

    def guided(self, vehicle: VehicleState, now: float) -> Sequence | str:
        self.yaw.reset()
        return Sequence("guided", [self._mode_step(self.our_mode, _COPTER_MODES[self.our_mode])], now)

    def takeoff(self, vehicle: VehicleState, now: float) -> Sequence | str:
        if vehicle.height is None or vehicle.yaw is None:
            return "takeoff needs LOCAL_POSITION_NED and ATTITUDE to climb to a height: none yet (no EKF origin?)"
        speeds = self.speeds(vehicle)
        if speeds is None:
            return "takeoff needs WPNAV_SPEED_UP from the vehicle: not read yet"
        ground = vehicle.height
        altitude, climb = self.config.takeoff_altitude_m, min(self.config.takeoff_climb_mps, speeds[0])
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


class _VelocityReference:
    """The horizontal velocity (NED) PX4 is asked to hold: it integrates the commanded acceleration from the
    measured velocity and never leads it by more than `lead` (m/s), so a vehicle that cannot follow (or a
    command that paused) never leaves a target far away."""

    MAX_STEP = 0.25  # s: a longer gap between commands starts again from the measured velocity

    def __init__(self, lead: float):
        self.lead = lead
        self.value: np.ndarray | None = None
        self._time: float | None = None

    def reset(self) -> None:
        self.value = self._time = None

    def advance(self, accel, measured, now: float) -> np.ndarray:
        measured = np.asarray(measured, dtype=np.float64)
        if self.value is None or not 0.0 <= now - self._time <= self.MAX_STEP:
            self.value = measured.copy()
        else:
            self.value = self.value + np.asarray(accel, dtype=np.float64) * (now - self._time)
        lead = self.value - measured
        norm = float(np.linalg.norm(lead))
        if norm > self.lead:
            self.value = measured + lead * (self.lead / norm)
        self._time = now
        return self.value


class PX4(Autopilot):
    name = "px4"
    label = "PX4"
    mav_autopilot = mavlink.MAV_AUTOPILOT_PX4
    our_mode = "OFFBOARD"
    HOLD_MODE = "LOITER"  # AUTO_LOITER, "Hold": where PX4 boots, and from where it takes off
    VELOCITY_ACCELERATION_YAW_RATE = 0x0507  # ignore position, vertical acceleration and yaw
    PRIMING = 1.0  # s of setpoints before OFFBOARD is requested (PX4 refuses it otherwise)
    REACHED = 0.9  # of the take-off altitude climbed: the take-off is done
    PARAMS = ("COM_OBL_RC_ACT", "COM_OF_LOSS_T", "MIS_TAKEOFF_ALT")
    # COM_OBL_RC_ACT: what PX4 does when offboard setpoints stop. Without RC, the modes that need a pilot's
    # sticks (0-2) descend and land, as PX4 SIH did with 0; only 5 (Hold) holds where it is.
    OFFBOARD_LOSS = {0: "Position mode", 1: "Altitude mode", 2: "Manual", 3: "Return", 4: "Land", 5: "Hold",
                     6: "Terminate", 7: "Disarm"}
    NEEDS_A_PILOT = (0, 1, 2)
    # The velocity sent leads the measured one by this many times the reference's lead: what the
    # feed-forward misses (drag, PX4's derivative term) builds up in the reference, and PX4's soft velocity
    # loop (about half its nominal gain on SIH) closes it within about a second instead of three: on the
    # simulated PX4, about 0.9 of a held 1 m/s^2 over 2 s with SIH's response, and no overshoot on a stiff one.
    REFERENCE_GAIN = 3.0

    def __init__(self, config):
        super().__init__(config)
        self.blind_hovers = 0  # commands flown as hover because velocity or yaw was not known yet
        self.velocity = _VelocityReference(config.velocity_lead_mps)

    def param_value(self, message) -> float:
        if message.param_type in _PX4_INT_TYPES:  # PX4 sends integers bytewise, in the float's bytes
            return float(struct.unpack("<i", struct.pack("<f", message.param_value))[0])
        return float(message.param_value)

    def link_loss_hazard(self, vehicle: VehicleState) -> str | None:
        p = vehicle.params
        action, timeout = p.get("COM_OBL_RC_ACT"), p.get("COM_OF_LOSS_T")
        if action is None or timeout is None:
            return "COM_OBL_RC_ACT and COM_OF_LOSS_T not read from the vehicle yet"
        if timeout * 1000.0 <= self.config.deadman_ms:
            return f"COM_OF_LOSS_T = {timeout:g} s is not longer than link.deadman_ms = {self.config.deadman_ms:g}"
        action = int(action)
        if action == 5 or (action in self.NEEDS_A_PILOT and vehicle.rc_receiver):
            return None
        what = self.OFFBOARD_LOSS.get(action, str(action))
        if action in self.NEEDS_A_PILOT:
            consequence = "with no RC receiver it descends and lands"
        elif action == 4 and self.config.link_loss_landing_ok:
            return None
        else:
            consequence = {3: "it flies home", 4: "it lands"}.get(action, "it falls")
        return f"COM_OBL_RC_ACT = {action} ({what}): when our setpoints stop {consequence}; set 5 (Hold)"

    def leave_our_mode(self) -> None:
        self.velocity.reset()

    def _target(self, vehicle: VehicleState, now: float, velocity_ned, accel_ned, yaw_rate: float):
        return mavlink.MAVLink_set_position_target_local_ned_message(
            _time_ms(now), *vehicle.target, mavlink.MAV_FRAME_LOCAL_NED, self.VELOCITY_ACCELERATION_YAW_RATE,
            0.0, 0.0, 0.0, *(float(v) for v in velocity_ned), *(float(a) for a in accel_ned), 0.0, yaw_rate,
        )  # fmt: skip

    def setpoint(self, control: Control, vehicle: VehicleState, now: float):
        if vehicle.velocity is None or vehicle.yaw is None:
            self.blind_hovers += 1
            return self.hover(vehicle, now)
        vz, wz = control.vz_mps, control.wz_radps
        accel_en = yaw_to_world(np.array([control.ax_mps2, control.ay_mps2]), frames.yaw_ned_to_enu(vehicle.yaw))
        accel_ne = frames.enu_to_ned([accel_en[0], accel_en[1], 0.0])[:2]
        measured = vehicle.velocity[:2]
        lead = self.velocity.advance(accel_ne, measured, now) - measured
        target = measured + self.REFERENCE_GAIN * lead
        return self._target(vehicle, now, (target[0], target[1], -vz), (accel_ne[0], accel_ne[1], 0.0), -wz)

    def hover(self, vehicle: VehicleState, now: float):
        self.velocity.reset()
        return self._target(vehicle, now, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)

    def guided(self, vehicle: VehicleState, now: float) -> Sequence | str:
        if vehicle.airborne is not True or not vehicle.armed:
            return "take off first: PX4 on the ground refuses to arm in OFFBOARD (takeoff leaves it for Hold)"
        _, main, sub = mavutil.px4_map[self.our_mode]
        self.velocity.reset()
        steps = [
            Step(
                f"stream hover setpoints for {self.PRIMING:g} s",
                done=lambda v, elapsed: elapsed >= self.PRIMING,
                stream=self.hover,
            ),
            self._mode_step(self.our_mode, main, sub, stream=self.hover),
        ]
        return Sequence("guided", steps, now)

    def hold_mode_step(self) -> Step:
        _, main, sub = mavutil.px4_map[self.HOLD_MODE]
        return self._mode_step(self.HOLD_MODE, main, sub)

    def takeoff(self, vehicle: VehicleState, now: float) -> Sequence | str:
        if vehicle.height is None:
            return "takeoff needs LOCAL_POSITION_NED to know when it is up: none yet"
        altitude, ground = self.config.takeoff_altitude_m, vehicle.height
        name = "MIS_TAKEOFF_ALT"

        def climbed(v: VehicleState, _) -> bool:
            # Done from the landed state and the height climbed, never from a mode alone: PX4 boots in the
            # mode its take-off ends in, and its 1 Hz HEARTBEAT lags EXTENDED_SYS_STATE.
            target = v.params.get(name, altitude)
            return (v.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR and v.height is not None
                    and v.height - ground >= self.REACHED * target)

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
                done=climbed,
                command=lambda v, k: command_long(v, mavlink.MAV_CMD_NAV_TAKEOFF, k, 0.0, 0.0, 0.0, *[_NAN] * 4),
                command_id=mavlink.MAV_CMD_NAV_TAKEOFF,
                retry=1.0,
                timeout=20.0,
            ),
        ]
        if vehicle.mode != self.HOLD_MODE:
            # A PX4 that landed reports OFFBOARD while disarmed and refuses to arm until its mode changes;
            # on the ground a mode change is safe.
            steps.insert(0, self.hold_mode_step())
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


_PX4_INT_TYPES = (mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32, mavlink.MAV_PARAM_TYPE_INT16,
                  mavlink.MAV_PARAM_TYPE_UINT16, mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT8)


FLAVOURS = {cls.mav_autopilot: cls for cls in (ArduPilotCopter, PX4)}
