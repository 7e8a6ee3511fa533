"""What a simulated autopilot says of itself: its HEARTBEAT and the streams it sends (at the rates
asked with MAV_CMD_SET_MESSAGE_INTERVAL, or once with MAV_CMD_REQUEST_MESSAGE), each message built from
the world's truth as the vehicle would report it.

`Telemetry` is a part of follower.sim.vehicles.mavlink.MavlinkVehicle. The local origin (the "EKF
origin") is the world origin; GLOBAL_POSITION_INT places it at a fixed latitude.
"""

from __future__ import annotations

import math
from collections import Counter

from follower.sim.vehicles.wire import finite, mavlink, ned_yaw, quaternion_from_euler, world_to_ned

MAX_STREAM_HZ = 100.0  # faster requests are served at this rate (the process must keep up on 2 cores)
ORIGIN = (46.0110, 8.9580, 273.0)  # lat, lon (deg), altitude AMSL (m) of the local origin (Lugano)
EARTH_RADIUS = 6378137.0

# Message ids a vehicle can stream, and the builder method of each.
STREAMS = {
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: "_sys_status",
    mavlink.MAVLINK_MSG_ID_ATTITUDE: "_attitude",
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "_attitude_quaternion",
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "_local_position_ned",
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "_global_position_int",
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "_extended_sys_state",
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: "_home_position",
}
POSITION_MESSAGES = {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                     mavlink.MAVLINK_MSG_ID_HOME_POSITION}


class Telemetry:
    """The HEARTBEAT, the streams and their schedule (see the module docstring)."""

    AUTOPILOT: int  # HEARTBEAT.autopilot
    DEFAULT_STREAMS: dict[int, float] = {}  # msgid -> Hz before anyone asks
    FIRMWARE: tuple[int, int, int]
    CAPABILITIES: int
    # What the autopilot answers to an interval or a request for a message it does not have.
    UNKNOWN_STREAM_RESULT: int
    UNKNOWN_MESSAGE_RESULT: int

    def _init_streams(self) -> None:
        self.intervals: dict[int, float] = {m: 1.0 / hz for m, hz in self.DEFAULT_STREAMS.items()}
        self._due: dict[int, float] = dict.fromkeys(self.intervals, 0.0)
        self._next_heartbeat = 0.0
        self.requests: Counter = Counter()  # message id asked for with MAV_CMD_REQUEST_MESSAGE -> count

    def outgoing(self, now: float) -> list[bytes]:
        """Datagrams to send now: queued replies, then the heartbeat and the streams that are due."""
        messages, self._outbox = self._outbox, []
        if now >= self._next_heartbeat:
            self._next_heartbeat = max(self._next_heartbeat + 1.0, now + 0.5)
            messages.append(self._heartbeat())
        for msgid, interval in self.intervals.items():
            if now < self._due[msgid]:
                continue
            # Next due on the interval's grid, so the mean rate is exact; after a stall, start afresh.
            self._due[msgid] = self._due[msgid] + interval if self._due[msgid] + interval > now else now + interval
            msg = self.message(msgid, now)
            if msg is not None:
                messages.append(msg)
        return [self._pack(m) for m in messages]

    def next_due(self) -> float:
        """World time of the next heartbeat or stream message."""
        return min([self._next_heartbeat, *self._due.values()])

    def message(self, msgid: int, now: float):
        """The message `msgid` as it stands now, or None if the vehicle has nothing to say (no position)."""
        fault = self.odometry_fault
        if fault is not None and now >= fault["until"]:
            fault = self.odometry_fault = None
        if fault is not None:
            if fault["mode"] == "stop" and msgid in POSITION_MESSAGES:
                return None
            if fault["mode"] == "freeze" and msgid in fault["frozen"]:
                return fault["frozen"][msgid]
        if msgid in POSITION_MESSAGES and not self.has_position(now):
            return None
        if msgid == mavlink.MAVLINK_MSG_ID_HOME_POSITION and self.home is None:
            return None
        return getattr(self, STREAMS[msgid])(now)

    def _set_interval(self, msgid: float, interval_us: float, now: float) -> int:
        if not finite(msgid, interval_us):
            return mavlink.MAV_RESULT_DENIED
        msgid = int(msgid)
        if msgid not in STREAMS:
            self.statustext(f"No stream for mavlink id ({msgid})", mavlink.MAV_SEVERITY_INFO)
            return self.UNKNOWN_STREAM_RESULT
        if interval_us == 0:  # the autopilot's default rate
            hz = self.DEFAULT_STREAMS.get(msgid, 0.0)
            interval = 1.0 / hz if hz > 0 else None
        elif interval_us < 0:
            interval = None
        else:
            interval = max(interval_us * 1e-6, 1.0 / MAX_STREAM_HZ)
        if interval is None:
            self.intervals.pop(msgid, None)
            self._due.pop(msgid, None)
        else:
            self.intervals[msgid] = interval
            self._due[msgid] = now
        return mavlink.MAV_RESULT_ACCEPTED

    def _request_message(self, msgid: float, now: float) -> int:
        if not finite(msgid):
            return mavlink.MAV_RESULT_DENIED
        msgid = int(msgid)
        if msgid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._outbox.append(self._autopilot_version())
            return mavlink.MAV_RESULT_ACCEPTED
        if msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self._outbox.append(self._heartbeat())
            return mavlink.MAV_RESULT_ACCEPTED
        if msgid not in STREAMS:
            return self.UNKNOWN_MESSAGE_RESULT
        msg = self.message(msgid, now)
        if msg is None:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # e.g. no position yet
        self._outbox.append(msg)
        return mavlink.MAV_RESULT_ACCEPTED

    def _boot_ms(self, now: float) -> int:
        return int(self.clock_rate * now * 1000.0) & 0xFFFFFFFF

    def _heartbeat(self):
        if self.in_failsafe():
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, self.AUTOPILOT, self.base_mode(),
                                         self.custom_mode(), status)

    def _euler(self) -> tuple[float, float, float]:
        s = self.state
        return -float(s.tilt[1]), -float(s.tilt[0]), ned_yaw(s.yaw)

    def _attitude(self, now: float):
        roll, pitch, yaw = self._euler()
        return self.mav.attitude_encode(self._boot_ms(now), roll, pitch, yaw, 0.0, 0.0, -float(self.state.wz))

    def _attitude_quaternion(self, now: float):
        q = quaternion_from_euler(*self._euler())
        return self.mav.attitude_quaternion_encode(self._boot_ms(now), *q, 0.0, 0.0, -float(self.state.wz))

    def _local_position_ned(self, now: float):
        p, v = world_to_ned(self.state.position), world_to_ned(self.state.velocity)
        return self.mav.local_position_ned_encode(self._boot_ms(now), *p, *v)

    @staticmethod
    def _lat_lon(position) -> tuple[int, int]:
        north, east, _ = world_to_ned(position)
        lat = ORIGIN[0] + math.degrees(north / EARTH_RADIUS)
        lon = ORIGIN[1] + math.degrees(east / (EARTH_RADIUS * math.cos(math.radians(ORIGIN[0]))))
        return int(round(lat * 1e7)), int(round(lon * 1e7))

    def _global_position_int(self, now: float):
        s = self.state
        lat, lon = self._lat_lon(s.position)
        home_z = self.home[2] if self.home is not None else 0.0
        v = world_to_ned(s.velocity) * 100.0
        heading = int(round(math.degrees(ned_yaw(s.yaw)) * 100.0)) % 36000
        return self.mav.global_position_int_encode(
            self._boot_ms(now), lat, lon, int(round((ORIGIN[2] + s.position[2]) * 1000.0)),
            int(round((s.position[2] - home_z) * 1000.0)), *(int(round(c)) for c in v), heading)

    def _home_position(self, now: float):
        lat, lon = self._lat_lon(self.home)
        x, y, z = world_to_ned(self.home)
        return self.mav.home_position_encode(lat, lon, int(round((ORIGIN[2] + self.home[2]) * 1000.0)),
                                             x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(now * 1e6))

    def _sys_status(self, now: float):
        sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
        if self.has_position(now):
            sensors |= mavlink.MAV_SYS_STATUS_AHRS
        return self.mav.sys_status_encode(sensors, sensors, sensors, 200, 16200, 500 if self.armed else 20, 95,
                                          0, 0, 0, 0, 0, 0)

    def _landed_state(self) -> int:
        if not self.armed or (self.landed and self.world.on_ground):
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        return mavlink.MAV_LANDED_STATE_LANDING if self.mode == "LAND" else mavlink.MAV_LANDED_STATE_IN_AIR

    def _extended_sys_state(self, now: float):
        return self.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, self._landed_state())

    def _autopilot_version(self):
        major, minor, patch = self.FIRMWARE
        version = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
        return self.mav.autopilot_version_encode(self.CAPABILITIES, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                 0, 0, 0x5EA1_F011_0E00_0001)
