"""A simulated autopilot's modes and operator actions: the MAV_CMDs it runs (arm and disarm, mode
changes by command or SET_MODE, take-off, land, the stream requests), their COMMAND_ACKs and
STATUSTEXTs, and the pilot's RC mode switch. The autopilot itself (ArduPilot's, PX4's) answers the
hooks: which modes exist, which it refuses and why, what arming needs.

`ModesAndActions` is a part of follower.sim.vehicles.mavlink.MavlinkVehicle.
"""

from __future__ import annotations

import math
from collections import Counter, deque

import numpy as np

from follower.sim.vehicles.wire import COMPONENT_ID, finite, mavlink

FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: skip the checks (arm or disarm in the air)
RESULT_NAMES = {v: e.name for v, e in mavlink.enums["MAV_RESULT"].items()}


class ModesAndActions:
    """Modes, arming, the MAV_CMDs and their acknowledgements (see the module docstring)."""

    NAME: str
    START_MODE: str
    HEARTBEAT_ON_MODE_CHANGE = False  # PX4 reports a new mode in its next 1 Hz HEARTBEAT only
    # What the autopilot answers to a refused arm, disarm in the air or mode change, and under which
    # command id it acknowledges a SET_MODE message.
    ARM_REFUSED: int
    DISARM_REFUSED: int
    MODE_REFUSED: int
    SET_MODE_ACK_COMMAND: int

    def _init_modes(self) -> None:
        self.mode = self.START_MODE
        self.armed = False
        self.armed_at = -math.inf
        self.home: np.ndarray | None = None  # where it first knew its position, then where it was armed
        self.flew = False  # airborne since it was armed
        self._idle_since: float | None = None
        self.commands: Counter = Counter()  # MAV_CMD id -> count
        self.acks: deque = deque(maxlen=32)
        self.statustexts: deque = deque(maxlen=16)

    # -- the autopilot's answers -------------------------------------------------------------------

    def mode_refusal(self, name: str, now: float) -> str | None:
        """Why the autopilot will not switch to `name` now (a STATUSTEXT), or None."""
        raise NotImplementedError

    def arm_refusal(self, now: float) -> str | None:
        raise NotImplementedError

    def enter_mode(self, name: str, now: float) -> None:
        """Reset what the new mode starts from."""

    def custom_mode(self) -> int:
        raise NotImplementedError

    def base_mode(self) -> int:
        raise NotImplementedError

    def mode_from_command(self, custom: float, sub: float) -> str | None:
        """The mode DO_SET_MODE's param2 (custom mode) and param3 (sub mode) name, or None."""
        raise NotImplementedError

    def mode_from_custom(self, custom_mode: int) -> str | None:
        """The mode a HEARTBEAT / SET_MODE custom_mode names, or None."""
        raise NotImplementedError

    def mode_alias(self, name: str) -> str | None:
        raise NotImplementedError

    def takeoff(self, params: list[float], now: float) -> int:
        raise NotImplementedError

    def land(self, now: float) -> int:
        raise NotImplementedError

    def in_failsafe(self) -> bool:
        return False

    def auto_disarm_delay(self) -> float:
        """Seconds armed on the floor, not asked to climb, before the autopilot disarms by itself."""
        raise NotImplementedError

    # -- modes and arming --------------------------------------------------------------------------

    def set_mode(self, name: str, now: float) -> tuple[bool, str]:
        """Switch modes if the autopilot allows it: (done, why not)."""
        reason = self.mode_refusal(name, now)
        if reason is not None:
            self.statustext(reason, mavlink.MAV_SEVERITY_WARNING)
            return False, reason
        if name != self.mode:
            self.mode = name
            self.enter_mode(name, now)
            if self.HEARTBEAT_ON_MODE_CHANGE:
                self._outbox.append(self._heartbeat())
        return True, f"mode {name}"

    def arm(self, now: float, force: bool) -> int:
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        reason = None if force else self.arm_refusal(now)
        if reason is not None:
            self.statustext(reason, mavlink.MAV_SEVERITY_CRITICAL)
            return self.ARM_REFUSED
        self.armed, self.flew, self._idle_since, self.armed_at = True, False, None, now
        self.home = self.state.position.copy()
        self.world.motors = True
        self.enter_mode(self.mode, now)  # the mode's targets start from where it is armed
        return mavlink.MAV_RESULT_ACCEPTED

    def disarm(self, now: float, force: bool = False, reason: str = "") -> int:
        if self.airborne and self.armed and not force:
            self.statustext("Disarming denied: not landed", mavlink.MAV_SEVERITY_CRITICAL)
            return self.DISARM_REFUSED
        if self.armed and reason:
            self.statustext(reason, mavlink.MAV_SEVERITY_INFO)
        self.armed = False
        self.world.motors = False
        return mavlink.MAV_RESULT_ACCEPTED

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.statustexts.append(text)
        self._outbox.append(self.mav.statustext_encode(severity, text.encode()[:50]))

    def pilot(self, mode: str) -> tuple[bool, str]:
        """The simulated pilot's RC mode switch: the mode changes at once if the autopilot allows it."""
        name = self.mode_alias(mode.strip().upper())
        if name is None:
            return False, f"{self.NAME} has no mode {mode!r}"
        return self.set_mode(name, self.clock())

    # -- commands in -------------------------------------------------------------------------------

    def _on_command_long(self, msg, now: float) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(msg, msg.command, params, now)

    def _on_command_int(self, msg, now: float) -> None:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._command(msg, msg.command, params, now)

    def _command(self, msg, command: int, params: list[float], now: float) -> None:
        if getattr(msg, "target_component", 0) not in (0, COMPONENT_ID):
            return
        self.commands[command] += 1
        result = self.command(command, params, now)
        self._ack(msg, command, result)

    def _ack(self, msg, command: int, result: int) -> None:
        self.acks.append({"command": command, "result": RESULT_NAMES.get(result, str(result))})
        self._outbox.append(self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                        msg.get_srcComponent()))

    def command(self, command: int, p: list[float], now: float) -> int:
        """Run one MAV_CMD; the MAV_RESULT to acknowledge."""
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p[0], p[1], now)
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            self.requests[str(int(p[0])) if finite(p[0]) else "nan"] += 1
            return self._request_message(p[0], now)
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._outbox.append(self._autopilot_version())
            return mavlink.MAV_RESULT_ACCEPTED
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return mavlink.MAV_RESULT_DENIED
            force = finite(p[1]) and int(p[1]) == FORCE_MAGIC  # NaN: unset (MAVSDK's way with PX4)
            return self.arm(now, force) if p[0] == 1.0 else self.disarm(now, force)
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            return self._do_set_mode(p[0], p[1], p[2], now)
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self.takeoff(p, now)
        if command == mavlink.MAV_CMD_NAV_LAND:
            return self.land(now)
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _do_set_mode(self, base: float, custom: float, sub: float, now: float) -> int:
        sub = sub if finite(sub) else 0.0  # NaN: no sub mode
        if not finite(base, custom):
            return mavlink.MAV_RESULT_DENIED
        if not int(base) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return self._switch_to(self.mode_from_command(custom, sub), now)

    def _switch_to(self, name: str | None, now: float) -> int:
        if name is None:
            self.statustext("Unknown flight mode", mavlink.MAV_SEVERITY_WARNING)
            return self.MODE_REFUSED
        ok, _ = self.set_mode(name, now)
        return mavlink.MAV_RESULT_ACCEPTED if ok else self.MODE_REFUSED

    def _on_set_mode(self, msg, now: float) -> None:
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            result = self._switch_to(self.mode_from_custom(msg.custom_mode), now)
        self._ack(msg, self.SET_MODE_ACK_COMMAND, result)
