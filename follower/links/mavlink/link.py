"""The MAVLink vehicle link (follower.core.io.Link) for ArduPilot Copter and PX4, as a companion computer.

run() owns the transport and, on the event loop, the periodic work: our HEARTBEAT at 1 Hz, requests
for the telemetry we need (MAV_CMD_SET_MESSAGE_INTERVAL, repeated until it flows: ArduPilot streams
nothing unasked, and forgets after a reboot), and the steps of operator actions. Received messages
update what we know of the vehicle; odometry comes from LOCAL_POSITION_NED and ATTITUDE, its time
mapped onto ours through TIMESYNC round trips (follower.links.mavlink.timesync). At connect the link
reads the parameters that say what the vehicle does when our link dies (Autopilot.PARAMS) and reports
a vehicle that would not hold as a hazard, which the supervisor will not engage with. What the vehicle
says (STATUSTEXT) and its battery reach status; its words also complete a refused action's message.

The vehicle is the configured system and component (vehicle_system_id, vehicle_component_id); with
a signing key, every frame is signed and only frames signed with it count (codec). Odometry that no
small quadrotor can fly (follower.core.plausibility) is published marked implausible, for the
supervisor's fault, and never enters the vehicle state our setpoints are built from. Every setpoint
is bounded once more on its way out (PX4: speed within max_velocity_mps; ArduPilot's tilt and thrust
are bounded where they are built), and send() and hover() return what went out, for the flight log.

Movement setpoints are only sent while the vehicle is in our mode, armed and airborne: a pilot who
switches mode takes the vehicle from us at once, and we never ask for our mode back on our own.

The dead-man is follower.links.base's, in its own thread on the link's clock: when no setpoint (from
send(), hover() or an operator action's steps) has gone out for deadman_ms while the vehicle is in our
mode and armed, it streams the autopilot's hover at 20 Hz until setpoints resume. A thread, so that it
holds even while the event loop is blocked. One lock guards the vehicle state, the codec and the socket
writes; the HEARTBEAT stays on the loop, so a daemon that hangs still lets the vehicle's own GCS
failsafe notice. What the run task repeats (HEARTBEAT, TIMESYNC, stream, parameter and version requests)
goes out at most once a period each, by one rule (`Every`).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time

import numpy as np

from follower.core.io import Battery, Connection, LinkHealth, OdometrySample, VehicleMessage
from follower.core.plausibility import OdometryCheck, OdometryLimits
from follower.core.types import HOVER, Control
from follower.links.base import LinkBase
from follower.links.mavlink import frames
from follower.links.mavlink.autopilots import (
    FLAVOURS,
    Autopilot,
    Sequence,
    VehicleState,
    command_long,
    command_name,
    result_name,
)
from follower.links.mavlink.codec import Codec, mavlink, mavutil, signing_timestamp
from follower.links.mavlink.signing import read_key_file
from follower.links.mavlink.timesync import VehicleTime
from follower.links.mavlink.transport import open_transport, parse_address

log = logging.getLogger(__name__)

PERIOD = 0.05  # s: the run task's step (action steps, stream requests, flushing)
DEADMAN_PERIOD = 0.05  # s: the dead-man's look, and its hover rate while engaged
HEARTBEAT_PERIOD = 1.0  # s
STATE_HZ = 5.0  # EXTENDED_SYS_STATE
STATUS_HZ = 1.0  # SYS_STATUS: battery, RC receiver
REQUEST_RETRY = 1.0  # s between requests for a stream (or a parameter) that does not come
TIMESYNC_PERIOD = 0.5  # s between TIMESYNC requests
MAX_FEEDFORWARD = 5.0  # m/s^2: the largest horizontal acceleration feed-forward a PX4 setpoint carries
HEARTBEAT_MAVLINK_VERSION = 3  # HEARTBEAT.mavlink_version: 3 for MAVLink 1.0 and later, by the standard


class Every:
    """At most once a period per key: the one rule for everything the run task repeats until it is
    answered or for good. Times on the link's clock."""

    def __init__(self):
        self._last: dict[tuple, float] = {}

    def due(self, key: tuple, now: float, period: float) -> bool:
        """Whether `key` is due at `now`; if so, it counts as done now."""
        if now - self._last.get(key, -math.inf) < period:
            return False
        self._last[key] = now
        return True

    def forget(self, kind: str) -> None:
        """Make every key of `kind` (its first element) due again."""
        self._last = {key: t for key, t in self._last.items() if key[0] != kind}


class MavlinkLink(LinkBase):
    NAME = "mavlink"
    COUNTERS = ("suppressed", "hover_suppressed", "nonfinite", "reordered", "implausible", "bounded")
    WATCH_PERIOD = DEADMAN_PERIOD
    UNSUPPORTED = {"emergency": "MAVLink has no emergency stop here: use the RC kill switch on the pilot's transmitter"}

    def __init__(self, config, clock):
        """`config` as follower.config.MavlinkLink (duck-typed); `clock.now()` in seconds.
        A malformed address or signing key file raises ValueError here."""
        super().__init__(config, clock)
        self.address = parse_address(config.address)
        key = read_key_file(config.signing_key) if config.signing_key is not None else None
        self._codec = Codec(config.system_id, vehicle=(config.vehicle_system_id, config.vehicle_component_id),
                            key=key, timestamp=signing_timestamp(time.time()))
        self._transport = open_transport(self.address, self._on_bytes, self._on_connect,
                                         peer_timeout=config.heartbeat_timeout_s)
        self._odometry_check = OdometryCheck(OdometryLimits(
            config.odometry_max_speed_mps, config.odometry_max_accel_mps2, config.odometry_max_jump_m))
        self._implausible: str | None = None  # why the last implausible odometry was refused
        self._plausible_time = -math.inf  # measurement time of the newest plausible LOCAL_POSITION_NED
        self._vehicle = VehicleState()
        self._autopilot: Autopilot | None = None
        self._unfit: str | None = "no HEARTBEAT from the vehicle yet"  # why this vehicle may not be flown
        self._heartbeat: float | None = None
        self._awaiting_heartbeat = False  # an outage ended, but no HEARTBEAT has come since
        self._last_receive: float | None = None
        self._switched_away = False  # left our mode since we last saw it
        self._latest: OdometrySample | None = None
        self._time = VehicleTime()
        self._sequence: Sequence | None = None
        self._land_done = False  # a land we asked for completed; not repeated until we fly it again
        self._every = Every()
        self._streams = {
            mavlink.MAVLINK_MSG_ID_ATTITUDE: config.telemetry_hz,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: config.telemetry_hz,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: STATE_HZ,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: STATUS_HZ,
        }
        self._firmware: str | None = None  # from AUTOPILOT_VERSION, asked for once connected
        self._seen: dict[int, float] = {}
        self._last_ack: dict | None = None

    # -- the Link contract ---------------------------------------------------------------------

    async def run(self) -> None:
        if self._closing.is_set():
            return
        self._start_watching()
        transport = asyncio.ensure_future(self._transport.run())
        try:
            while not self._closing.is_set():
                if transport.done():
                    transport.result()  # a socket that cannot be bound ends the link with its error
                    break
                self._periodic(self.clock.now())
                await asyncio.sleep(PERIOD)
        finally:
            self.close()
            transport.cancel()
            await asyncio.gather(transport, return_exceptions=True)

    def latest(self) -> OdometrySample | None:
        return self._latest

    def health(self, now: float) -> LinkHealth:
        with self._lock:
            v, sequence = self._vehicle, self._sequence
            refusal = self._refusal(now)
            hazard = self._autopilot.link_loss_hazard(v) if self._autopilot and refusal is None else None
            return LinkHealth(
                connection=self._connection(now),
                last_receive=self._last_receive,
                accepts_commands=refusal is None,
                reason=refusal or "",
                mode=v.mode,
                armed=v.armed,
                airborne=v.airborne,
                battery=v.battery,
                messages=tuple(v.messages),
                link_loss_hazard=hazard,
                detail={
                    "autopilot": self._autopilot.label if self._autopilot else None,
                    "vehicle_system": self._codec.vehicle[0] if self._codec.vehicle else None,
                    "last_ack": self._last_ack,
                    "action": {"state": sequence.state, "message": sequence.message} if sequence else None,
                    "deadman": self.deadman.engaged,
                    "streams": {mavlink.mavlink_map[i].msgname: i in self._seen for i in self._streams},
                    "vehicle_time": self._time.health(),
                    "firmware": self._firmware,
                    "failsafe_params": {name: v.params.get(name) for name in self._autopilot.PARAMS}
                    if self._autopilot else None,
                    "last_implausible": self._implausible,
                    **self.counts.as_dict(),
                    "codec": self._codec.counters(),
                    "transport": self._transport.counters(),
                },
            )

    def _send(self, control: Control | None, now: float) -> dict | None:
        """The setpoint that went out (its MAVLink fields), or None when none did."""
        with self._lock:
            if self._refusal(now) is not None:
                self.counts.add("suppressed")
                return None
            if control is None:  # not a valid command: the zero command, counted
                self.counts.add("nonfinite")
                control = HOVER
            return self._send_setpoint(self._autopilot.setpoint(control, self._vehicle, now), now)

    def hover(self, now: float) -> dict | None:
        with self._lock:
            if not self._ours_and_armed() or (self._sequence and self._sequence.streaming):
                self.counts.add("hover_suppressed")
                return None
            return self._send_setpoint(self._autopilot.hover(self._vehicle, now), now)

    def land(self, now: float) -> None:
        """Start landing unless it is under way, done, or the pilot has since taken the vehicle back."""
        with self._lock:
            if self._unfit or self._vehicle.mode == "LAND" or self._land_done:
                return
            if self._sequence and self._sequence.running:
                if self._sequence.action == "land":
                    return
                self._sequence.cancel("land requested")
            self._sequence = self._autopilot.land(self._vehicle, now)
            log.info("land: %s", self._sequence.message)

    def _act(self, action: str, now: float) -> tuple[bool, str]:
        with self._lock:
            if self._connection(now) is not Connection.CONNECTED:
                return False, f"{action} refused: the vehicle is not connected"
            if self._unfit:
                return False, f"{action} refused: {self._unfit}"
            if self._sequence and self._sequence.running:
                return False, f"{action} refused: {self._sequence.message} is still under way"
            v, ap = self._vehicle, self._autopilot
            if action == "guided" and v.mode == ap.our_mode and v.armed and v.airborne:
                return True, f"already in {ap.our_mode}"
            if action in ("arm", "disarm") and v.armed is (action == "arm"):
                return True, f"already {action}ed"
            if action == "arm":
                started = ap.arm(v, now, True)
            elif action == "disarm":
                if not v.landed:
                    return False, "disarm refused: the vehicle does not report being landed; land first"
                started = ap.arm(v, now, False)
            elif action == "takeoff":
                if v.airborne:
                    return False, "takeoff refused: already airborne"
                started = ap.takeoff(v, now)
            else:
                started = ap.guided(v, now)
            if isinstance(started, str):
                return False, f"{action} refused: {started}"
            self._sequence = started
            return True, f"{action} started: " + ", then ".join(step.name for step in started.steps)

    def _on_close(self) -> None:
        self._transport.close()

    # -- state ---------------------------------------------------------------------------------

    def _connection(self, now: float) -> Connection:
        if self._heartbeat is None:
            return Connection.CONNECTING
        # Any message from the autopilot is a sign of life: one HEARTBEAT lost on a lossy radio is not a
        # lost link. The mode it reports must still be recent: two HEARTBEATs may go missing, not three,
        # and after an outage the link is back only with a HEARTBEAT (a pilot may have switched meanwhile).
        timeout = self.config.heartbeat_timeout_s
        if self._awaiting_heartbeat or now - self._last_receive > timeout or now - self._heartbeat > 2.0 * timeout:
            return Connection.LOST
        return Connection.CONNECTED

    def _ours_and_armed(self) -> bool:
        v = self._vehicle
        return self._unfit is None and v.mode == self._autopilot.our_mode and v.armed is True

    def _landing(self) -> bool:
        """Whether we asked for the landing now under way (or done)."""
        return self._land_done or bool(self._sequence and self._sequence.action == "land" and self._sequence.running)

    def _refusal(self, now: float) -> str | None:
        """Why our movement commands would not act now; None when they would."""
        connection = self._connection(now)
        if connection is Connection.CONNECTING:
            return self._transport.fault or "no HEARTBEAT from the vehicle yet"
        if connection is Connection.LOST:
            fault = self._transport.fault  # a serial device gone, a TCP peer refusing: say so
            return f"no HEARTBEAT for {now - self._heartbeat:.1f} s" + (f" ({fault})" if fault else "")
        if self._unfit:
            return self._unfit
        v, ours = self._vehicle, self._autopilot.our_mode
        if v.mode != ours:
            if v.mode == "LAND" and self._landing():
                return "mode LAND: landing, as asked"
            if self._switched_away:
                return f"mode {v.mode}: the pilot (or a failsafe) switched away from {ours}"
            return f"mode {v.mode}: not {ours} (the operator's 'guided' enters it)"
        if not v.armed:
            return "disarmed"
        if v.airborne is None:
            return "landed state unknown (no EXTENDED_SYS_STATE yet)"
        if not v.airborne:
            return "landed"
        if self._sequence and self._sequence.running:
            return f"operator action under way: {self._sequence.message}"
        return self._autopilot.missing(v)

    # -- receiving -----------------------------------------------------------------------------

    def _on_connect(self) -> None:
        with self._lock:
            self._seen.clear()
            self._every.forget("stream")

    def _on_bytes(self, data: bytes, datagram: bool) -> bool:
        """Whether `data` held a valid message from the vehicle's autopilot."""
        now = self.clock.now()
        valid = False
        with self._lock:
            for message in self._codec.feed(data, datagram=datagram):
                if message.get_srcComponent() != self._codec.vehicle[1]:
                    continue  # another component of the vehicle (a gimbal, a camera): not the autopilot
                valid = True
                if self._last_receive is not None and now - self._last_receive > self.config.heartbeat_timeout_s:
                    self._awaiting_heartbeat = True  # after an outage, only a HEARTBEAT says what mode it is in
                self._last_receive = now
                self._seen[message.get_msgId()] = now
                handler = self._HANDLERS.get(message.get_type())
                if handler is not None:
                    handler(self, message, now)
        return valid

    def _on_heartbeat(self, m, now: float) -> None:
        self._heartbeat = now
        self._awaiting_heartbeat = False
        self._vehicle.target = self._codec.vehicle
        cls = FLAVOURS.get(m.autopilot)
        if cls is None:
            entry = mavlink.enums["MAV_AUTOPILOT"].get(m.autopilot)
            self._autopilot = None
            self._unfit = f"autopilot {entry.name if entry else m.autopilot} is not supported (ArduPilot or PX4 only)"
            self._vehicle.mode = mavutil.mode_string_v10(m)
        else:
            if not isinstance(self._autopilot, cls):
                self._autopilot = cls(self.config)
            ap = self._autopilot
            self._unfit = ap.unsupported(m)
            if ap.name != self.config.autopilot:
                said = self.config.autopilot
                self._unfit = f"the vehicle is {ap.label} but the configuration says {said!r}: no commands"
            mode = ap.mode_name(m)
            if mode != ap.our_mode and self._vehicle.mode == ap.our_mode:
                ap.leave_our_mode()
                if not self._landing():
                    self._switched_away = True
                    log.warning("vehicle left %s for %s", ap.our_mode, mode)
                    if self._sequence:
                        self._sequence.cancel(f"the vehicle left {ap.our_mode} for {mode}")
            elif mode == ap.our_mode:
                self._switched_away = self._land_done = False
            self._vehicle.mode = mode
        self._vehicle.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def _on_timesync(self, m, now: float) -> None:
        if m.tc1 == 0:  # the vehicle asks for our time (PX4 does): answer, as its own mapping needs
            self._write(mavlink.MAVLink_timesync_message(int(now * 1e9), m.ts1))
        else:
            self._time.round_trips.answer(m.tc1, m.ts1, now)

    def _on_statustext(self, m, now: float) -> None:
        text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
        text = "".join(c if c.isprintable() else "?" for c in text.rstrip("\x00"))
        entry = mavlink.enums["MAV_SEVERITY"].get(m.severity)
        severity = entry.name.removeprefix("MAV_SEVERITY_") if entry else str(m.severity)
        self._vehicle.messages.append(VehicleMessage(now, severity, text))
        log.log(logging.WARNING if m.severity <= mavlink.MAV_SEVERITY_WARNING else logging.INFO, "vehicle: %s", text)

    def _on_sys_status(self, m, now: float) -> None:
        voltage = m.voltage_battery / 1000.0 if m.voltage_battery not in (0, 0xFFFF) else None
        remaining = float(m.battery_remaining) if 0 <= m.battery_remaining <= 100 else None
        self._vehicle.battery = Battery(voltage, remaining)
        rc = mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        self._vehicle.rc_receiver = bool(m.onboard_control_sensors_present & m.onboard_control_sensors_health & rc)

    def _on_attitude(self, m, now: float) -> None:
        if math.isfinite(m.yaw):
            self._vehicle.yaw = float(m.yaw)
            self._time.to_clock(m.time_boot_ms, now)
        else:
            self.counts.add("nonfinite")

    def _on_local_position(self, m, now: float) -> None:
        position = np.array([m.x, m.y, m.z], dtype=np.float64)
        velocity = np.array([m.vx, m.vy, m.vz], dtype=np.float64)
        if not (np.all(np.isfinite(position)) and np.all(np.isfinite(velocity))):
            self.counts.add("nonfinite")
            return
        v = self._vehicle
        measured = self._time.to_clock(m.time_boot_ms, now)
        if measured < self._plausible_time:
            self.counts.add("reordered")  # an older estimate overtaken by a newer one: keep the newer
            return
        implausible = self._odometry_check.check(measured, frames.ned_to_enu(position), frames.ned_to_enu(velocity))
        if implausible is None:
            v.position, v.velocity = position, velocity
            self._plausible_time = measured  # (an implausible sample's time, maybe forged, orders nothing)
        else:  # published for the supervisor's fault; our setpoints keep the last plausible estimate
            count = self.counts.add("implausible")
            self._implausible = implausible
            if count == 1 or count % 1000 == 0:
                log.warning("implausible odometry (%d so far): %s", count, implausible)
        if v.yaw is not None:
            odometry = frames.odometry_from_ned(position, velocity, v.yaw)
            self._latest = OdometrySample(odometry, time=measured, received=now, landed=v.landed,
                                          implausible=implausible)

    def _on_extended_sys_state(self, m, now: float) -> None:
        self._vehicle.landed_state = m.landed_state

    def _on_command_ack(self, m, now: float) -> None:
        self._vehicle.acks[m.command] = (m.result, now)
        if m.command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._last_ack = {"command": command_name(m.command), "result": result_name(m.result), "time": now}

    def _on_autopilot_version(self, m, now: float) -> None:
        v = m.flight_sw_version
        name = self._autopilot.label if self._autopilot else "autopilot"
        self._firmware = f"{name} {(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"

    def _on_param_value(self, m, now: float) -> None:
        value = self._autopilot.param_value(m) if self._autopilot else float(m.param_value)
        if math.isfinite(value):
            self._vehicle.params[m.param_id] = value

    _HANDLERS = {
        "HEARTBEAT": _on_heartbeat,
        "ATTITUDE": _on_attitude,
        "LOCAL_POSITION_NED": _on_local_position,
        "EXTENDED_SYS_STATE": _on_extended_sys_state,
        "COMMAND_ACK": _on_command_ack,
        "PARAM_VALUE": _on_param_value,
        "AUTOPILOT_VERSION": _on_autopilot_version,
        "TIMESYNC": _on_timesync,
        "STATUSTEXT": _on_statustext,
        "SYS_STATUS": _on_sys_status,
    }

    # -- sending -------------------------------------------------------------------------------

    def _write(self, message) -> None:
        self._transport.write(self._codec.encode(message))

    def _send_setpoint(self, message, now: float) -> dict | None:
        message = self._bounded(message)
        if message is None:  # the autopilot cannot build one yet (e.g. no attitude known)
            self.counts.add("suppressed")
            return None
        self._write(message)
        self.deadman.commanded(now)
        return sent_fields(message)

    def _bounded(self, message):
        """`message` within the limits every setpoint we send keeps, whoever built it; None if it cannot be."""
        if message is None:
            return None
        if message.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            limit = self.config.max_velocity_mps
            v = np.array([message.vx, message.vy, message.vz], dtype=np.float64)
            a = np.array([message.afx, message.afy], dtype=np.float64)
            if not (np.all(np.isfinite(v)) and np.all(np.isfinite(a)) and math.isfinite(message.yaw_rate)):
                self.counts.add("bounded")
                message.vx = message.vy = message.vz = message.yaw_rate = message.afx = message.afy = 0.0  # hover
                return message
            accel = math.hypot(a[0], a[1])
            if accel > MAX_FEEDFORWARD:  # the fence bounds the command far below this: only a bug gets here
                self.counts.add("bounded")
                message.afx, message.afy = (float(c * MAX_FEEDFORWARD / accel) for c in a)
            speed = math.hypot(v[0], v[1])
            if speed > limit or abs(v[2]) > limit:
                self.counts.add("bounded")
                scale = min(1.0, limit / speed) if speed > 0.0 else 1.0
                message.vx, message.vy = float(v[0] * scale), float(v[1] * scale)
                message.vz = float(np.clip(v[2], -limit, limit))
            return message
        if message.get_type() == "SET_ATTITUDE_TARGET":
            values = [*message.q, message.thrust]
            if not all(math.isfinite(x) for x in values) or not 0.0 <= message.thrust <= 1.0:
                self.counts.add("bounded")
                return None  # built bounded (max_tilt_deg, thrust in [0, 1]): anything else is a bug
        return message

    def _periodic(self, now: float) -> None:
        """What the run task sends on its own, each message at most once its period (`Every`)."""
        with self._lock:
            for message in self._due_messages(now):
                self._write(message)
            if self._sequence and self._sequence.running:
                self._step_sequence(now)
            self._transport.flush()

    def _due_messages(self, now: float) -> list:
        """Our HEARTBEAT; once the vehicle is heard: a request for each stream that has not come at its
        rate while other messages did (measured against the latest message, so that a stalled loop or a
        silent link does not count as a stream gone missing; the rate matters: PX4 streams
        LOCAL_POSITION_NED unasked, but slowly), for each parameter the autopilot class needs until it
        has answered, and for the firmware version; and a TIMESYNC round trip."""
        due, v = self._every.due, self._vehicle
        messages = []
        if due(("heartbeat",), now, HEARTBEAT_PERIOD):
            messages.append(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE,
                HEARTBEAT_MAVLINK_VERSION,
            ))  # fmt: skip
        if self._heartbeat is None:
            return messages
        for message_id, hz in self._streams.items():
            seen = self._seen.get(message_id)
            missing = seen is None or self._last_receive - seen > 3.0 / hz
            if missing and due(("stream", message_id), now, REQUEST_RETRY):
                messages.append(command_long(v, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, message_id, 1e6 / hz))
        for name in self._autopilot.unread_params(v) if self._autopilot is not None else ():
            if due(("param", name), now, REQUEST_RETRY):
                messages.append(mavlink.MAVLink_param_request_read_message(*v.target, name.encode(), -1))
        if self._firmware is None and due(("version",), now, REQUEST_RETRY):
            version = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            messages.append(command_long(v, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, version))
        if due(("timesync",), now, TIMESYNC_PERIOD):
            messages.append(mavlink.MAVLink_timesync_message(0, self._time.round_trips.request(now)))
        return messages

    def _step_sequence(self, now: float) -> None:
        sequence = self._sequence
        before = sequence.message
        commands, setpoints = sequence.poll(self._vehicle, now)
        for message in commands:
            self._write(message)
        for message in setpoints:
            self._send_setpoint(message, now)
        if sequence.message != before:
            log.info("%s", sequence.message)
        if sequence.action == "land" and sequence.state == "done":
            self._land_done = True

    # -- the dead-man (follower.links.base runs it) ----------------------------------------------

    def _deadman_may_hover(self, now: float) -> bool:
        """In our mode and armed, unless an operator action streams its own setpoints."""
        streaming = self._sequence is not None and self._sequence.streaming
        return not streaming and self._ours_and_armed()

    def _deadman_hover(self, now: float) -> bool:
        message = self._bounded(self._autopilot.hover(self._vehicle, now))
        if message is not None:
            self._write(message)
        return message is not None


def sent_fields(message) -> dict:
    """A setpoint message as the flight log records it: its type and fields (numbers as floats)."""
    fields = {"type": message.get_type()}
    for name in message.get_fieldnames():
        value = getattr(message, name)
        fields[name] = [float(x) for x in value] if isinstance(value, (list, tuple)) else value
    return fields
