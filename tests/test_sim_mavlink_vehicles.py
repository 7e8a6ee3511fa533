"""The simulated ArduCopter and PX4 against what the real autopilots did (as their SITL builds behaved).

The client side is raw pymavlink, independent of our adapter (follower.links.mavlink): its bytes go to
the vehicle either in-process on a virtual clock (`Bench`: the autopilot's semantics, in seconds of
simulated time that take milliseconds), or over a real loopback UDP socket to `follower sim vehicle` in
its own process, in real time; and an independent implementation, MAVSDK-Python 4.x (C++ MAVSDK), flies
both. What the vehicle did is read from the world's truth, not from its own telemetry.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
os.environ["MAVLINK_DIALECT"] = "ardupilotmega"
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from follower.sim.vehicles.ardupilot import SimArduCopter  # noqa: E402
from follower.sim.vehicles.mavlink import parse_address  # noqa: E402
from follower.sim.vehicles.wire import quaternion_from_euler  # noqa: E402
from follower.sim.vehicles.px4 import SimPX4  # noqa: E402
from follower.sim.vehicles.world import TruthClient, VehicleWorld  # noqa: E402
from tests.sockets import free_port

ROOT = Path(__file__).resolve().parents[1]
MAVSDK_PYTHON = ROOT / ".peers" / "mavsdk" / "bin" / "python"
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
GUIDED_NOGPS, GUIDED, LOITER, LAND_ACM = 20, 4, 5, 9
PX4_OFFBOARD, PX4_POSCTL = 6, 3
PX4_AUTO_LOITER = (4, 3)  # main mode AUTO, sub mode LOITER


def q(roll=0.0, pitch=0.0, yaw=0.0) -> list[float]:
    """A MAVLink attitude quaternion from FRD/NED Euler angles (rad)."""
    return quaternion_from_euler(roll, pitch, yaw)


def ned_heading(world_yaw: float) -> float:
    return math.pi / 2 - world_yaw


class Client:
    """The ground-station end: a pymavlink codec of its own (system 255, component 190)."""

    def __init__(self):
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def pack(self, msg) -> bytes:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    @staticmethod
    def decode(data: bytes) -> list:
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        return [m for m in parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]

    def command(self, command: int, *params: float):
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        return self.mav.command_long_encode(1, 1, command, 0, *p)

    def attitude(self, mask: int, quat, thrust: float, rates=(0.0, 0.0, 0.0)):
        return self.mav.set_attitude_target_encode(0, 1, 1, mask, quat, *rates, thrust)

    def velocity_ned(self, vn: float, ve: float, vd: float, mask: int = 0x0DC7, yaw=0.0, yaw_rate=0.0,
                     frame=mavlink.MAV_FRAME_LOCAL_NED):
        return self.mav.set_position_target_local_ned_encode(0, 1, 1, frame, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0,
                                                             yaw, yaw_rate)

    def accel_ned(self, an: float, ae: float, ad: float):
        return self.mav.set_position_target_local_ned_encode(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0C3F,
                                                             0, 0, 0, 0, 0, 0, an, ae, ad, 0, 0)


class Bench(Client):
    """A simulated vehicle in this process on a virtual clock: the client's bytes in, its bytes out."""

    def __init__(self, cls, start=(0.0, 0.0, 0.0, 0.0), **options):
        super().__init__()
        self.world = VehicleWorld(0, start=start, params=cls.drone_params)
        self.vehicle = cls(self.world, "udpin:127.0.0.1:0", **options)
        self.t = 0.0
        self.inbox: list = []  # everything the vehicle sent, decoded, with its time: (t, msg)

    def close(self):
        self.vehicle.close()

    def send(self, msg) -> None:
        self.vehicle.receive(self.pack(msg), self.t)

    def run(self, seconds: float, each=None, every: float = 0.05, dt: float = 0.01) -> None:
        """Advance `seconds`; call each() (e.g. send a setpoint) every `every` s."""
        next_each = self.t
        for _ in range(int(round(seconds / dt))):
            if each is not None and self.t >= next_each - 1e-9:
                each()
                next_each += every
            self.t = round(self.t + dt, 9)
            self.world.step_to(self.t)
            self.vehicle.update(self.t)
            for data in self.vehicle.outgoing(self.t):
                self.inbox += [(self.t, m) for m in self.decode(data)]

    def ack(self, command_msg) -> int:
        """Send a command, return the result of its COMMAND_ACK."""
        start = len(self.inbox)
        self.send(command_msg)
        self.run(0.01)
        acks = [m for _, m in self.inbox[start:] if m.get_type() == "COMMAND_ACK"]
        assert acks, "no COMMAND_ACK"
        return acks[-1].result

    def received(self, kind: str, since: float = -1.0) -> list:
        return [m for t, m in self.inbox if m.get_type() == kind and t > since]

    @property
    def s(self):
        return self.world.flight.drone.state

    def mode(self) -> str:
        return self.vehicle.mode


@pytest.fixture
def ardupilot():
    bench = Bench(SimArduCopter)
    yield bench
    bench.close()


@pytest.fixture
def px4():
    bench = Bench(SimPX4)
    yield bench
    bench.close()


def nogps_flying(b: Bench, height: float = 1.5) -> None:
    """ArduPilot armed in GUIDED_NOGPS and climbed to about `height` m, then holding it."""
    assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED_NOGPS)) == ACCEPTED
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ACCEPTED
    heading = ned_heading(b.s.yaw)
    climb = lambda: b.send(b.attitude(7, q(yaw=heading), 0.75 if b.s.position[2] < height else 0.5))  # noqa: E731
    b.run(height / 1.25 + 2.0, each=climb)


# -- ArduPilot: streams ------------------------------------------------------------------------------


def test_ardupilot_streams_nothing_until_asked_then_exactly_the_requested_rate(ardupilot):
    b = ardupilot
    b.run(3.0)
    assert {m.get_type() for _, m in b.inbox} == {"HEARTBEAT"}
    beats = [t for t, m in b.inbox if m.get_type() == "HEARTBEAT"]
    assert np.allclose(np.diff(beats), 1.0, atol=0.011)  # 1 Hz
    hb = b.received("HEARTBEAT")[0]
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.custom_mode == 0 and hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mavlink.MAV_STATE_STANDBY

    assert b.ack(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 20_000)) == ACCEPTED  # 50 Hz
    assert b.ack(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 33_333)) == ACCEPTED  # 30 Hz
    t0 = b.t
    b.run(4.0)
    assert len(b.received("ATTITUDE", t0)) == pytest.approx(200, abs=2)
    assert len(b.received("LOCAL_POSITION_NED", t0)) == pytest.approx(120, abs=2)
    assert not b.received("GLOBAL_POSITION_INT")
    times = [m.time_boot_ms for m in b.received("ATTITUDE", t0)]
    assert np.all(np.diff(times) > 0) and abs(times[-1] / 1000 - b.t) < 0.05  # time_boot_ms: the world's clock

    assert b.ack(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1)) == ACCEPTED  # stop
    assert b.ack(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 0)) == ACCEPTED  # default: 0 on ArduPilot
    t1 = b.t
    b.run(1.0)
    assert not b.received("ATTITUDE", t1 + 0.01) and not b.received("LOCAL_POSITION_NED", t1 + 0.01)
    assert b.ack(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000)) == mavlink.MAV_RESULT_DENIED


def test_ardupilot_answers_request_message_and_the_older_request_data_stream(ardupilot):
    b = ardupilot
    assert b.ack(b.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)) == ACCEPTED
    version = b.received("AUTOPILOT_VERSION")[0]
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert b.ack(b.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 33)) == ACCEPTED
    assert len(b.received("GLOBAL_POSITION_INT")) == 1  # once, not a stream
    assert b.ack(b.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999)) == mavlink.MAV_RESULT_FAILED
    b.send(b.mav.request_data_stream_encode(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 10, 1))
    b.send(b.mav.request_data_stream_encode(1, 1, mavlink.MAV_DATA_STREAM_EXTRA1, 20, 1))
    t0 = b.t
    b.run(2.0)
    assert len(b.received("GLOBAL_POSITION_INT", t0)) == pytest.approx(20, abs=1)
    assert len(b.received("LOCAL_POSITION_NED", t0)) == pytest.approx(20, abs=1)
    assert len(b.received("ATTITUDE", t0)) == pytest.approx(40, abs=1)
    b.send(b.mav.request_data_stream_encode(1, 1, mavlink.MAV_DATA_STREAM_ALL, 0, 0))
    t1 = b.t
    b.run(1.0)
    assert not b.received("ATTITUDE", t1 + 0.01)


def test_ardupilot_has_no_local_position_before_its_ekf_origin():
    b = Bench(SimArduCopter, ekf_origin_delay=5.0)
    try:
        assert b.ack(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 100_000)) == ACCEPTED
        b.run(4.0)
        assert not b.received("LOCAL_POSITION_NED")
        assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED)) == mavlink.MAV_RESULT_FAILED
        assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED_NOGPS)) == ACCEPTED  # needs no position
        b.run(2.0)
        first = b.received("LOCAL_POSITION_NED")[0]
        assert first.time_boot_ms >= 5000
        assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED)) == ACCEPTED
    finally:
        b.close()


# -- ArduPilot: GUIDED_NOGPS -------------------------------------------------------------------------


def test_ardupilot_thrust_is_a_climb_rate_and_075_climbs_from_the_ground(ardupilot):
    b = ardupilot
    b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED_NOGPS))
    heading = ned_heading(b.s.yaw)
    b.run(1.0, each=lambda: b.send(b.attitude(7, q(yaw=heading), 0.75)))
    assert b.s.position[2] == 0.0 and b.vehicle.received["SET_ATTITUDE_TARGET"] > 0  # not armed: stays put
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ACCEPTED
    b.run(2.0, each=lambda: b.send(b.attitude(7, q(yaw=heading), 0.75)))
    assert b.s.velocity[2] == pytest.approx((0.75 - 0.5) * 2 * 2.5, abs=0.1)  # WPNAV_SPEED_UP 250 cm/s
    b.run(2.0, each=lambda: b.send(b.attitude(7, q(yaw=heading), 0.5)))
    assert abs(b.s.velocity[2]) < 0.05  # 0.5 holds
    z = b.s.position[2]
    b.run(2.0, each=lambda: b.send(b.attitude(7, q(yaw=heading), 0.3)))
    assert b.s.velocity[2] == pytest.approx((0.3 - 0.5) * 2 * 1.5, abs=0.1)  # WPNAV_SPEED_DN 150 cm/s
    assert b.s.position[2] < z
    # The parameters change it: a slower WPNAV_SPEED_UP climbs slower.
    b.send(b.mav.param_set_encode(1, 1, b"WPNAV_SPEED_UP", 100.0, mavlink.MAV_PARAM_TYPE_REAL32))
    b.run(2.0, each=lambda: b.send(b.attitude(7, q(yaw=heading), 1.0)))
    assert b.s.velocity[2] == pytest.approx(1.0, abs=0.1)
    assert b.received("PARAM_VALUE")[-1].param_value == 100.0


def test_ardupilot_guid_options_bit_3_makes_thrust_thrust(ardupilot):
    b = ardupilot
    b.send(b.mav.param_set_encode(1, 1, b"GUID_OPTIONS", 8, mavlink.MAV_PARAM_TYPE_INT32))
    nogps_flying(b)  # 0.5 now is more than hover thrust (0.35): it keeps climbing
    assert b.s.velocity[2] > 1.0


def test_ardupilot_pitch_down_flies_forward_along_its_heading_and_roll_right_goes_right():
    b = Bench(SimArduCopter, start=(0.0, 0.0, 0.0, 1.0))  # heading 1 rad counter-clockwise from x
    try:
        nogps_flying(b)
        heading = ned_heading(1.0)
        b.run(2.0, each=lambda: b.send(b.attitude(7, q(pitch=math.radians(-10), yaw=heading), 0.5)))
        v = b.s.velocity[:2]
        along = v @ [math.cos(1.0), math.sin(1.0)]
        assert along > 1.0 and abs(v @ [-math.sin(1.0), math.cos(1.0)]) < 0.15 * along
        assert b.s.tilt[0] == pytest.approx(math.radians(10), abs=math.radians(2))  # tilted forward
        assert abs(b.s.yaw - 1.0) < 0.05
        b.send(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 20_000))
        b.run(1.0, each=lambda: b.send(b.attitude(7, q(roll=math.radians(8), yaw=heading), 0.5)))
        roll = b.received("ATTITUDE")[-1]
        assert roll.roll == pytest.approx(math.radians(8), abs=math.radians(2)) and b.s.tilt[1] < 0  # right
        assert roll.yaw == pytest.approx(heading, abs=0.05)
    finally:
        b.close()


def test_ardupilot_reaches_the_attitude_within_2_degrees_in_about_04_s(ardupilot):
    b = ardupilot
    nogps_flying(b)
    heading = ned_heading(b.s.yaw)
    b.run(0.4, each=lambda: b.send(b.attitude(7, q(pitch=math.radians(-12), yaw=heading), 0.5)))
    assert b.s.tilt[0] == pytest.approx(math.radians(12), abs=math.radians(2))


def test_ardupilot_levels_and_holds_altitude_after_guid_timeout(ardupilot):
    b = ardupilot
    nogps_flying(b)
    heading = ned_heading(b.s.yaw)
    b.run(1.0, each=lambda: b.send(b.attitude(7, q(pitch=math.radians(-10), yaw=heading), 0.6)))
    assert b.s.tilt[0] > math.radians(8) and b.s.velocity[2] > 0.3
    b.run(2.5)  # silence, less than GUID_TIMEOUT (3 s): still flying the last target
    assert b.s.tilt[0] > math.radians(8)
    b.run(1.0)
    assert abs(b.s.tilt[0]) < math.radians(1) and abs(b.s.velocity[2]) < 0.1 and abs(b.s.wz) < 0.05
    assert b.mode() == "GUIDED_NOGPS" and b.vehicle.armed
    assert b.received("HEARTBEAT")[-1].custom_mode == GUIDED_NOGPS


def test_ardupilot_body_rates_are_all_or_none(ardupilot):
    b = ardupilot
    nogps_flying(b)
    b.run(2.0, each=lambda: b.send(b.attitude(128, [1, 0, 0, 0], 0.5, rates=(0.0, 0.0, 0.5))))  # rates only
    assert b.s.wz == pytest.approx(-0.5, abs=0.05)  # yaw rate 0.5 rad/s clockwise (FRD) = -0.5 in our frame
    heading = ned_heading(b.s.yaw)
    b.run(1.0, each=lambda: b.send(b.attitude(7, q(pitch=math.radians(-10), yaw=heading), 0.5)))
    resets = b.vehicle.guided_resets
    b.send(b.attitude(128 | 3, [1, 0, 0, 0], 0.5, rates=(0.0, 0.0, 0.5)))  # uses only the yaw rate
    assert b.vehicle.guided_resets == resets + 1 and b.vehicle.guided == "hold"
    b.run(1.0)
    assert abs(b.s.tilt[0]) < math.radians(1)  # the reset dropped the pitch target at once
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)) == mavlink.MAV_RESULT_FAILED  # in the air
    assert b.vehicle.armed


# -- ArduPilot: GUIDED, LAND, modes ------------------------------------------------------------------


def guided_flying(b: Bench, altitude: float = 1.5) -> None:
    assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED)) == ACCEPTED
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ACCEPTED
    assert b.ack(b.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude)) == ACCEPTED
    b.run(altitude / 2.5 + 2.0)
    assert b.s.position[2] == pytest.approx(altitude, abs=0.15)


def test_ardupilot_guided_velocity_targets_fly_and_face_their_travel(ardupilot):
    b = ardupilot
    assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED)) == ACCEPTED
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ACCEPTED
    b.run(1.0, each=lambda: b.send(b.velocity_ned(0.0, 0.0, -1.0)))
    assert b.s.position[2] == 0.0  # on the floor, velocity targets do not take off: that is a takeoff
    assert b.ack(b.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5)) == ACCEPTED
    b.run(3.0)
    assert b.s.position[2] == pytest.approx(1.5, abs=0.15)
    b.run(5.0, each=lambda: b.send(b.velocity_ned(1.0, 0.0, 0.0)))  # north = world +y; yaw ignored (0x0DC7)
    assert b.s.velocity[1] == pytest.approx(1.0, abs=0.15) and abs(b.s.velocity[0]) < 0.15
    assert b.s.yaw == pytest.approx(math.pi / 2, abs=0.1)  # it turned to face north
    b.run(6.0, each=lambda: b.send(b.accel_ned(0.0, 0.5, 0.0)))  # acceleration only: east
    assert b.s.velocity[0] > 2.5  # accelerating east
    assert b.s.yaw == pytest.approx(math.atan2(b.s.velocity[1], b.s.velocity[0]), abs=0.15)  # facing its travel
    b.run(6.0)  # GUID_TIMEOUT: stops and holds
    assert np.linalg.norm(b.s.velocity) < 0.2 and b.mode() == "GUIDED"


def test_ardupilot_land_descends_and_disarms_on_the_floor(ardupilot):
    b = ardupilot
    guided_flying(b)
    assert b.ack(b.command(mavlink.MAV_CMD_NAV_LAND)) == ACCEPTED
    b.run(1.0)
    assert b.mode() == "LAND" and b.s.velocity[2] == pytest.approx(-0.5, abs=0.1)  # LAND_SPEED 50 cm/s
    b.run(3.5)
    assert b.s.position[2] == 0.0 and not b.vehicle.armed and not b.world.motors
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == mavlink.MAV_RESULT_FAILED  # LAND
    assert "Arm: Mode not armable" in b.vehicle.statustexts
    b.run(3.0)
    assert b.s.position[2] == 0.0 and np.all(b.s.velocity == 0.0)  # motors off on the floor: stays put


def test_ardupilot_disarms_in_the_air_only_when_forced(ardupilot):
    b = ardupilot
    guided_flying(b)
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)) == mavlink.MAV_RESULT_FAILED
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)) == ACCEPTED
    b.run(1.0)
    assert not b.world.motors and b.s.position[2] < 1.0  # falling


def test_ardupilot_pilot_mode_switch_holds_and_ignores_guided_targets(ardupilot):
    b = ardupilot
    guided_flying(b)
    b.run(2.0, each=lambda: b.send(b.velocity_ned(1.0, 0.0, 0.0)))
    ok, message = b.vehicle.pilot("LOITER")
    assert ok, message
    assert b.mode() == "LOITER"
    b.run(4.0, each=lambda: b.send(b.velocity_ned(1.0, 0.0, 0.0)))
    p = b.s.position.copy()
    b.run(2.0, each=lambda: b.send(b.velocity_ned(1.0, 0.0, 0.0)))
    assert np.linalg.norm(b.s.position - p) < 0.1  # holding, the targets ignored
    assert b.vehicle.truth_extra()["received"]["SET_POSITION_TARGET_LOCAL_NED"] > 100  # yet received
    assert b.received("HEARTBEAT")[-1].custom_mode == LOITER
    assert b.vehicle.pilot("NO_SUCH_MODE")[0] is False
    assert b.vehicle.pilot("AUTO")[0] is False and b.mode() == "LOITER"  # a mode not simulated


def test_ardupilot_parameters_list_read_set_with_real_defaults(ardupilot):
    b = ardupilot
    b.send(b.mav.param_request_list_encode(1, 1))
    b.run(0.05)
    values = {m.param_id: m.param_value for m in b.received("PARAM_VALUE")}
    assert values["GUID_TIMEOUT"] == 3.0 and values["ANGLE_MAX"] == 3000 and values["WPNAV_SPEED_UP"] == 250
    assert values["WPNAV_SPEED_DN"] == 150 and values["GUID_OPTIONS"] == 0
    assert {m.param_count for m in b.received("PARAM_VALUE")} == {len(values)}
    b.send(b.mav.param_set_encode(1, 1, b"GUID_TIMEOUT", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    b.send(b.mav.param_request_read_encode(1, 1, b"GUID_TIMEOUT", -1))
    b.send(b.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1))
    b.run(0.05)
    assert [m.param_value for m in b.received("PARAM_VALUE") if m.param_id == "GUID_TIMEOUT"][-2:] == [1.0, 1.0]
    assert b.vehicle.truth_extra()["param_misses"] == {"NO_SUCH_PARAM": 1}
    # GUID_TIMEOUT 1 s now: the target is dropped after 1 s.
    nogps_flying(b)
    heading = ned_heading(b.s.yaw)
    b.run(0.5, each=lambda: b.send(b.attitude(7, q(pitch=math.radians(-10), yaw=heading), 0.5)))
    b.run(1.5)
    assert abs(b.s.tilt[0]) < math.radians(1)


# -- PX4 ---------------------------------------------------------------------------------------------


def offboard_ready(b: Bench, setpoint) -> None:
    """Stream `setpoint` for 1 s (what PX4 wants before OFFBOARD), then switch and arm."""
    b.run(1.0, each=lambda: b.send(setpoint()))
    assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_OFFBOARD)) == ACCEPTED
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ACCEPTED


def test_px4_streams_its_defaults_and_takes_intervals(px4):
    b = px4
    b.run(2.0)
    hb = b.received("HEARTBEAT")[0]
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert ((hb.custom_mode >> 16) & 0xFF, hb.custom_mode >> 24) == PX4_AUTO_LOITER  # PX4 SIH boots in Hold
    assert len(b.received("ATTITUDE")) == pytest.approx(30, abs=1)  # PX4's 15 Hz default
    assert b.ack(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 10_000)) == ACCEPTED  # 100 Hz
    assert b.ack(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 33, -1)) == ACCEPTED
    t0 = b.t
    b.run(2.0)
    assert len(b.received("ATTITUDE", t0)) == pytest.approx(200, abs=2)
    assert not b.received("GLOBAL_POSITION_INT", t0 + 0.01)
    assert b.ack(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 0)) == ACCEPTED  # back to the default
    t1 = b.t
    b.run(2.0)
    assert len(b.received("ATTITUDE", t1)) == pytest.approx(30, abs=1)


def test_px4_refuses_offboard_without_a_setpoint_stream(px4):
    b = px4
    assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_OFFBOARD)) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert b.vehicle.statustexts[-1] == "Switching to Offboard is currently not available"
    b.run(0.3, each=lambda: b.send(b.velocity_ned(0, 0, 0, mask=0x05C7)))  # too short a stream
    assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_OFFBOARD)) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    b.run(1.0, each=lambda: b.send(b.velocity_ned(0, 0, 0, mask=0x05C7)))
    b.run(0.6)  # the stream stopped 0.6 s ago: stale
    assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_OFFBOARD)) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    offboard_ready(b, lambda: b.velocity_ned(0, 0, 0, mask=0x05C7))
    b.run(1.0, each=lambda: b.send(b.velocity_ned(0, 0, 0, mask=0x05C7)))
    hb = b.received("HEARTBEAT")[-1]
    assert b.mode() == "OFFBOARD" and (hb.custom_mode >> 16) & 0xFF == PX4_OFFBOARD
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mavlink.MAV_STATE_ACTIVE


def test_px4_tracks_velocity_and_yaw_rate_then_without_rc_lands_when_setpoints_stop(px4):
    b = px4
    climb = lambda: b.velocity_ned(0, 0, -1.5, mask=0x05C7)  # noqa: E731
    offboard_ready(b, climb)
    b.run(2.0, each=lambda: b.send(climb()))
    assert b.s.velocity[2] == pytest.approx(1.5, abs=0.1)  # vz -1.5 (NED) climbs
    b.run(6.0, each=lambda: b.send(b.velocity_ned(1.0, -0.5, 0.0, mask=0x05C7, yaw_rate=0.3)))
    assert b.s.velocity[1] == pytest.approx(1.0, abs=0.1) and b.s.velocity[0] == pytest.approx(-0.5, abs=0.1)
    assert b.s.wz == pytest.approx(-0.3, abs=0.05)  # 0x05C7 uses the yaw rate (clockwise positive in NED)
    stopped = b.t
    b.run(0.9)
    assert b.mode() == "OFFBOARD"
    b.run(0.2)  # COM_OF_LOSS_T (1 s) without setpoints
    # COM_OBL_RC_ACT = 0 (position mode) with no RC receiver: PX4 SIH descended at 0.7-0.84 m/s and landed.
    assert b.mode() == "LAND" and b.vehicle.failsafe
    assert "offboard lost, POSCTL without RC: landing" in b.vehicle.statustexts[-1]
    b.run(1.0)
    assert b.received("HEARTBEAT", stopped + 1.1)[-1].system_status == mavlink.MAV_STATE_CRITICAL
    assert b.s.velocity[2] == pytest.approx(-0.7, abs=0.1)
    b.run(2.0, each=lambda: b.send(b.velocity_ned(1.0, 0.0, 0.0, mask=0x05C7)))  # setpoints again: ignored
    assert b.mode() == "LAND"
    b.run(12.0)
    # Landed and disarmed, it reports OFFBOARD again, and refuses to arm there until its mode changes.
    assert b.s.position[2] == 0.0 and not b.vehicle.armed and b.mode() == "OFFBOARD"
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert b.vehicle.statustexts[-1] == "Arming denied: Resolve system health failures first"
    assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, *PX4_AUTO_LOITER)) == ACCEPTED
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ACCEPTED


def test_px4_with_an_rc_receiver_holds_in_position_mode_when_setpoints_stop():
    b = Bench(SimPX4, rc=True)
    try:
        hold = lambda: b.velocity_ned(0, 0, -1.0, mask=0x05C7)  # noqa: E731
        offboard_ready(b, hold)
        b.run(1.5, each=lambda: b.send(hold()))
        b.run(3.0)
        assert b.mode() == "POSCTL" and b.vehicle.failsafe and b.s.position[2] > 1.0
    finally:
        b.close()


def test_px4_offboard_loss_action_follows_com_obl_rc_act(px4):
    b = px4
    b.send(b.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", _bytewise(5), mavlink.MAV_PARAM_TYPE_INT32))
    b.run(0.05)
    assert b.vehicle.param("COM_OBL_RC_ACT") == 5
    hold = lambda: b.velocity_ned(0, 0, -1.0, mask=0x05C7)  # noqa: E731
    offboard_ready(b, hold)
    b.run(1.0, each=lambda: b.send(hold()))
    b.run(1.2)
    assert b.mode() == "LOITER"


def test_px4_attitude_thrust_is_raw_thrust(px4):
    b = px4
    heading = ned_heading(b.s.yaw)
    setpoint = lambda thrust: lambda: b.attitude(7, q(yaw=heading), thrust)  # noqa: E731
    offboard_ready(b, setpoint(0.6))
    b.run(3.0, each=lambda: b.send(setpoint(0.6)()))
    assert b.s.velocity[2] == pytest.approx(2.0, abs=0.3)  # 0.6 climbed about 2 m/s
    b.run(2.0, each=lambda: b.send(setpoint(0.5)()))
    assert abs(b.s.velocity[2]) < 0.1  # about 0.5 hovers
    b.run(2.0, each=lambda: b.send(b.attitude(7, q(pitch=math.radians(-10), yaw=heading), 0.5 / math.cos(0.17))))
    assert b.s.velocity[0] > 1.0  # pitch down: forward (heading 0 = world +x)


def test_px4_takeoff_climbs_to_mis_takeoff_alt_then_loiters_and_land_disarms(px4):
    b = px4
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ACCEPTED
    assert b.ack(b.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7)) == ACCEPTED  # as MAVSDK sends it
    b.run(0.5)
    assert b.mode() == "TAKEOFF"
    b.run(4.0)
    assert b.mode() == "LOITER" and b.s.position[2] == pytest.approx(2.5, abs=0.15)
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)) == mavlink.MAV_RESULT_DENIED  # in the air
    assert b.ack(b.command(mavlink.MAV_CMD_NAV_LAND)) == ACCEPTED
    b.run(4.5)
    assert b.mode() == "LAND" and b.s.position[2] == 0.0 and b.vehicle.armed  # COM_DISARM_LAND: 2 s
    b.run(2.5)
    assert not b.vehicle.armed


def test_px4_refuses_to_arm_when_left_in_offboard_after_landing(px4):
    b = px4
    climb = lambda: b.velocity_ned(0, 0, -1.0, mask=0x05C7)  # noqa: E731
    offboard_ready(b, climb)
    b.run(1.5, each=lambda: b.send(climb()))
    descend = lambda: b.velocity_ned(0, 0, 1.0, mask=0x05C7)  # noqa: E731
    b.run(6.0, each=lambda: b.send(descend()))
    assert not b.vehicle.armed and b.mode() == "OFFBOARD"  # landed, disarmed by itself
    b.run(0.5, each=lambda: b.send(descend()))
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_POSCTL)) == ACCEPTED
    assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ACCEPTED


def test_px4_pilot_switch_and_bytewise_parameters(px4):
    b = px4
    b.send(b.mav.param_request_read_encode(1, 1, b"COM_OBL_RC_ACT", -1))
    b.send(b.mav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1))
    b.run(0.05)
    values = {m.param_id: m for m in b.received("PARAM_VALUE")}
    assert values["COM_OF_LOSS_T"].param_value == 1.0
    assert values["COM_OBL_RC_ACT"].param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert _from_bytewise(values["COM_OBL_RC_ACT"].param_value) == 0
    climb = lambda: b.velocity_ned(0, 0, -1.0, mask=0x05C7)  # noqa: E731
    offboard_ready(b, climb)
    b.run(1.0, each=lambda: b.send(climb()))
    assert b.vehicle.pilot("POSCTL") == (True, "mode POSCTL")
    z = b.s.position[2]
    b.run(3.0, each=lambda: b.send(climb()))
    assert abs(b.s.position[2] - z) < 0.4 and b.mode() == "POSCTL"  # braked, holding; the setpoints ignored
    assert b.vehicle.pilot("AUTO.LOITER")[0] and b.mode() == "LOITER"


def _bytewise(value: int) -> float:
    import struct

    return struct.unpack("<f", struct.pack("<i", value))[0]


def _from_bytewise(value: float) -> int:
    import struct

    return struct.unpack("<i", struct.pack("<f", value))[0]


# -- bad input ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", [SimArduCopter, SimPX4])
def test_malformed_input_is_dropped_and_counted(cls):
    b = Bench(cls)
    try:
        good = b.pack(b.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
        corrupt = bytearray(good)
        corrupt[-1] ^= 0xFF  # bad CRC
        for data in (b"", b"\x00" * 3, b"garbage!" * 40, bytes(corrupt), good[:9], bytes(range(256)) * 4):
            b.vehicle.receive(data, b.t)
        assert b.vehicle.malformed >= 5
        guided = GUIDED if cls is SimArduCopter else PX4_POSCTL  # where setpoints are read
        assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, guided)) == ACCEPTED
        assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, math.nan)) == mavlink.MAV_RESULT_DENIED
        assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 3)) == mavlink.MAV_RESULT_DENIED
        b.send(b.attitude(7, [math.nan, 0, 0, 0], 0.5))
        b.send(b.velocity_ned(math.nan, 0, 0))
        b.send(b.mav.set_position_target_local_ned_encode(0, 1, 1, 99, 0x0DC7, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0))
        b.send(b.mav.param_set_encode(1, 1, b"\xff\xfe", 1.0, mavlink.MAV_PARAM_TYPE_REAL32))
        b.run(0.1)
        b.vehicle.receive(good, b.t)  # and it still answers
        b.run(0.05)
        assert b.received("AUTOPILOT_VERSION")
        assert b.world.flight.drone.state.position[2] == 0.0 and not b.vehicle.armed
        extra = json.loads(json.dumps(b.vehicle.truth_extra()))  # JSON-able for the side channel
        assert extra["malformed"] == b.vehicle.malformed and extra["rejected"] >= 1
    finally:
        b.close()


def test_connection_strings_are_checked():
    assert parse_address("udpin:127.0.0.1:14550").kind == "udpin"
    assert parse_address("udpout:localhost:14550").host == "127.0.0.1"
    for bad in ("udp:127.0.0.1:1", "udpin:10.1.2.3:14550", "udpout:127.0.0.1:0", "udpin:127.0.0.1:x",
                "udpin:127.0.0.1", "tcp:127.0.0.1:5760"):
        with pytest.raises(ValueError):
            parse_address(bad)


# -- over a real socket, `follower sim vehicle` in its own process -------------------------------------




class VehicleProcess:
    def __init__(self, protocol: str, listen: str, *extra: str):
        self.truth_endpoint = f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "follower.cli", "sim", "vehicle", "--protocol", protocol, "--listen", listen,
             "--truth", self.truth_endpoint, *extra], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], 30.0)
        line = self.proc.stdout.readline().strip() if ready else ""
        if line != "ready":
            self.proc.kill()
            pytest.fail(f"the vehicle did not say ready: {line!r} {self.proc.stderr.read()[-2000:]}")
        self.truth = TruthClient(self.truth_endpoint)

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(10)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(5)


class Link(Client):
    """A raw UDP socket with our own pymavlink codec."""

    def __init__(self, sock: socket.socket, peer=None):
        super().__init__()
        self.sock, self.peer = sock, peer
        self.sock.settimeout(0.2)

    def send(self, msg) -> None:
        self.sock.sendto(self.pack(msg), self.peer)

    def receive_for(self, seconds: float) -> list:
        """(arrival time, message) for everything that arrives within `seconds`."""
        out, deadline = [], time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            self.peer = self.peer or addr
            out += [(time.monotonic(), m) for m in self.decode(data)]
        return out

    def ack(self, msg, timeout: float = 2.0) -> int:
        self.send(msg)
        for _, m in self.receive_for_until(lambda m: m.get_type() == "COMMAND_ACK", timeout):
            return m.result
        pytest.fail(f"no COMMAND_ACK for {msg}")

    def receive_for_until(self, predicate, timeout: float):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for item in self.receive_for(0.05):
                if predicate(item[1]):
                    yield item
                    return


def wait_truth(vehicle: VehicleProcess, predicate, timeout: float, what: str) -> dict:
    deadline = time.monotonic() + timeout
    truth = None
    while time.monotonic() < deadline:
        truth = vehicle.truth.truth()
        if predicate(truth):
            return truth
        time.sleep(0.05)
    pytest.fail(f"timed out waiting for {what}: {truth and {k: truth[k] for k in ('mode', 'position', 'armed')}}")


def test_ardupilot_process_over_udp_streams_flies_and_obeys_the_pilot():
    port = free_port(socket.SOCK_DGRAM)
    vehicle = VehicleProcess("ardupilot", f"udpin:127.0.0.1:{port}")
    try:
        link = Link(socket.socket(socket.AF_INET, socket.SOCK_DGRAM), ("127.0.0.1", port))
        link.sock.bind(("127.0.0.1", 0))
        link.send(link.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        quiet = link.receive_for(1.5)
        assert {m.get_type() for _, m in quiet} == {"HEARTBEAT"}  # the vehicle answers whoever spoke, only that

        assert link.ack(link.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 20_000)) == ACCEPTED  # 50 Hz
        assert link.ack(link.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 50_000)) == ACCEPTED  # 20 Hz
        sample = link.receive_for(2.0)
        attitude = [t for t, m in sample if m.get_type() == "ATTITUDE"]
        local = [t for t, m in sample if m.get_type() == "LOCAL_POSITION_NED"]
        rate = lambda times: (len(times) - 1) / (times[-1] - times[0])  # noqa: E731
        assert rate(attitude) == pytest.approx(50, rel=0.1) and rate(local) == pytest.approx(20, rel=0.1)

        link.sock.sendto(b"\xfd\x09garbage that is not MAVLink", link.peer)
        assert link.ack(link.command(mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED_NOGPS)) == ACCEPTED
        assert link.ack(link.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ACCEPTED
        heading = ned_heading(vehicle.truth.truth()["yaw"])
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:  # thrust 0.75 from the floor: climbs
            link.send(link.attitude(7, q(yaw=heading), 0.75))
            link.receive_for(0.05)
        truth = wait_truth(vehicle, lambda s: s["position"][2] > 0.5, 2.0, "the climb")
        assert truth["velocity"][2] > 0.8 and truth["mode"] == "GUIDED_NOGPS" and truth["armed"]
        assert truth["received"]["SET_ATTITUDE_TARGET"] >= 20 and truth["malformed"] >= 1
        assert truth["setpoint"]["type_mask"] == 7 and truth["setpoint"]["thrust"] == pytest.approx(0.75)
        # The side channel's log holds every setpoint with its fields, on our clock; `since` cuts it.
        log = vehicle.truth.commands()
        assert len(log) == truth["received"]["SET_ATTITUDE_TARGET"]
        assert all(name == "SET_ATTITUDE_TARGET" and f["thrust"] == pytest.approx(0.75) for _, name, f in log)
        assert log[0][0] > t_end - 2.0 and log[-1][0] <= time.monotonic() and np.all(np.diff([t for t, _, _ in log]) >= 0)
        assert vehicle.truth.commands(since=log[-6][0]) == log[-5:]
        bad = vehicle.truth.request({"cmd": "commands", "since": "yesterday"})
        assert not bad["ok"] and "since" in bad["error"]

        ok = vehicle.truth.pilot("LOITER")
        assert ok["ok"], ok
        for _ in range(20):  # the pilot has the vehicle: our targets are ignored
            link.send(link.attitude(7, q(pitch=-0.3, yaw=heading), 0.75))
            link.receive_for(0.05)
        truth = vehicle.truth.truth()
        assert truth["mode"] == "LOITER" and max(abs(v) for v in truth["tilt"]) < math.radians(5)
        heartbeats = [m for _, m in link.receive_for(1.2) if m.get_type() == "HEARTBEAT"]
        assert heartbeats[-1].custom_mode == LOITER and heartbeats[-1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        link.sock.close()
    finally:
        assert vehicle.stop() == 0


def test_px4_process_sends_to_its_udpout_peer_and_fails_safe_when_setpoints_stop():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    vehicle = VehicleProcess("px4", f"udpout:127.0.0.1:{sock.getsockname()[1]}")
    try:
        link = Link(sock)
        first = link.receive_for(1.2)  # it talks first, like SITL's --out
        assert "HEARTBEAT" in {m.get_type() for _, m in first} and link.peer is not None
        assert link.ack(link.command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_OFFBOARD)) == \
            mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        climb = link.velocity_ned(0, 0, -1.0, mask=0x05C7)
        t_end = time.monotonic() + 1.1
        while time.monotonic() < t_end:
            link.send(climb)
            link.receive_for(0.05)
        assert link.ack(link.command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_OFFBOARD)) == ACCEPTED
        assert link.ack(link.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ACCEPTED
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            link.send(climb)
            link.receive_for(0.05)
        truth = wait_truth(vehicle, lambda s: s["position"][2] > 0.5, 2.0, "the climb")
        assert truth["mode"] == "OFFBOARD"
        stopped = truth["setpoint_time"]
        truth = wait_truth(vehicle, lambda s: s["mode"] != "OFFBOARD", 3.0, "the offboard-loss failsafe")
        assert truth["mode"] == "LAND" and truth["failsafe"] and truth["armed"]  # no RC: it lands
        assert 0.9 < truth["t"] - stopped < 1.5  # COM_OF_LOSS_T = 1 s
    finally:
        assert vehicle.stop() == 0
        sock.close()


@pytest.mark.parametrize("args, message", [
    (["--protocol", "nope", "--listen", "udpin:127.0.0.1:1"], "--protocol"),
    (["--protocol", "px4", "--listen", "udpin:192.168.1.2:14550"], "loopback"),
    (["--protocol", "ardupilot", "--listen", "udpin:127.0.0.1:14550", "--param", "NOPE=1"], "NOPE"),
    (["--protocol", "px4", "--listen", "udpin:127.0.0.1:14550", "--mirror", "udpin:127.0.0.1:14551"], "udpout"),
    (["--protocol", "bebop", "--listen", "127.0.0.1:44444", "--mirror", "udpout:127.0.0.1:14551"], "MAVLink"),
])
def test_the_vehicle_command_refuses_bad_arguments_in_one_line(args, message):
    out = subprocess.run([sys.executable, "-m", "follower.cli", "sim", "vehicle", *args], cwd=ROOT,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and out.stdout == ""
    assert len(out.stderr.strip().splitlines()) == 1 and message in out.stderr


# -- the independent peer: MAVSDK ---------------------------------------------------------------------


@pytest.mark.skipif(not MAVSDK_PYTHON.exists(), reason="MAVSDK peer missing: run scripts/peers.sh")
def test_mavsdk_connects_reads_telemetry_arms_and_flies_both_vehicles_in_offboard():
    runs = {}
    for protocol in ("ardupilot", "px4"):
        port = free_port(socket.SOCK_DGRAM)
        vehicle = VehicleProcess(protocol, f"udpout:127.0.0.1:{port}")
        peer = subprocess.Popen([str(MAVSDK_PYTHON), str(ROOT / "tests" / "peers" / "mavsdk_fly.py"),
                                 "--url", f"udpin://127.0.0.1:{port}"], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        runs[protocol] = (vehicle, peer)
    try:
        for protocol, (vehicle, peer) in runs.items():
            stdout, stderr = peer.communicate(timeout=60)
            assert peer.returncode == 0, stderr[-2000:]
            result = json.loads(stdout.strip().splitlines()[-1])
            assert result["connected"] and result["autopilot"] == {"ardupilot": "ARDUPILOT", "px4": "PX4"}[protocol]
            assert all(v == 1 for v in result["rates"].values()), result["rates"]  # set_rate_* accepted
            telemetry = result["telemetry"]
            assert telemetry["position"][0] == pytest.approx(46.011, abs=1e-4) and telemetry["armed"] is False
            assert telemetry["attitude"][2] == pytest.approx(90.0, abs=1.0)  # world yaw 0 (x) faces east
            assert telemetry["flight_mode"] == ("STABILIZED" if protocol == "ardupilot" else "HOLD")
            assert result["arm"] == 1 and result["armed_after_arm"] and result["takeoff"] == 1, result
            assert result["offboard_start"] == 1 and result["mode_in_offboard"] == "OFFBOARD", result
            north = result["ned_after"][0] - result["ned_before"][0]
            # 1 m/s north for 3 s; PX4's velocity loop is as soft as PX4 SIH's: about 1.5 s to reach 1 m/s
            assert north == (pytest.approx(3.0, abs=0.6) if protocol == "ardupilot" else pytest.approx(2.2, abs=0.5)), result
            assert result["offboard_stop"] == 1 and result["mode_after_stop"] == "HOLD", result
            truth = vehicle.truth.truth()
            assert truth["mode"] == ("BRAKE" if protocol == "ardupilot" else "LOITER")
            assert truth["received"]["SET_POSITION_TARGET_LOCAL_NED"] > 40 and truth["malformed"] == 0
            assert truth["rejected"] == 0 and truth["position"][2] > 1.5 and truth["armed"]
            assert truth["requests"].get(str(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))  # MAVSDK asked for it
            assert {int(m) for m in truth["streams"]} >= {30, 32, 33}  # the rates it set
    finally:
        for vehicle, peer in runs.values():
            if peer.poll() is None:
                peer.kill()
                peer.wait(5)
            assert vehicle.stop() == 0


# -- clocks, stalls and spool-up, as the real autopilots had them ---------------------------------------


@pytest.mark.parametrize("cls", [SimArduCopter, SimPX4])
def test_the_vehicle_clock_runs_at_its_rate_in_telemetry_and_timesync(cls):
    b = Bench(cls, clock_rate=0.994)
    try:
        b.send(b.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 100_000))
        b.run(10.0)
        first, last = b.received("ATTITUDE")[0], b.received("ATTITUDE")[-1]
        t = [tt for tt, m in b.inbox if m is first or m is last]
        assert (last.time_boot_ms - first.time_boot_ms) / 1000.0 == pytest.approx(0.994 * (t[1] - t[0]), abs=0.002)
        b.send(b.mav.timesync_encode(0, 123))
        b.run(0.01)
        (answer,) = b.received("TIMESYNC", b.t - 0.02)
        assert answer.ts1 == 123 and answer.tc1 * 1e-9 == pytest.approx(0.994 * b.t, abs=0.02)
    finally:
        b.close()


def test_ardupilot_spools_up_before_it_lifts():
    b = Bench(SimArduCopter, spool_up=3.3)
    try:
        assert b.ack(b.command(mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED_NOGPS)) == ACCEPTED
        assert b.ack(b.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ACCEPTED
        climb = lambda: b.attitude(7, q(yaw=ned_heading(b.s.yaw)), 0.8)  # noqa: E731
        b.run(3.0, each=lambda: b.send(climb()))
        assert b.s.position[2] == 0.0  # still spooling up
        b.run(1.5, each=lambda: b.send(climb()))
        assert b.s.position[2] > 0.3
    finally:
        b.close()


@pytest.mark.parametrize("protocol", ["ardupilot", "px4"])
def test_a_stopped_vehicle_process_continues_its_clock_from_where_it_stood(protocol):
    # As SITL and SIH in lockstep: SIGSTOP for 2 s, SIGCONT, and time_boot_ms goes on from where it stopped.
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    vehicle = VehicleProcess(protocol, f"udpout:127.0.0.1:{sock.getsockname()[1]}")
    try:
        link = Link(sock)
        link.receive_for(0.5)
        link.send(link.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 50_000))
        before = [m for _, m in link.receive_for(1.0) if m.get_type() == "ATTITUDE"][-1].time_boot_ms
        vehicle.proc.send_signal(signal.SIGSTOP)
        time.sleep(2.0)
        link.receive_for(0.05)  # whatever was in flight
        vehicle.proc.send_signal(signal.SIGCONT)
        after = [(t, m.time_boot_ms) for t, m in link.receive_for(1.0) if m.get_type() == "ATTITUDE"]
        assert after, "telemetry resumed"
        assert (after[0][1] - before) / 1000.0 < 0.5  # it stood still while stopped: no 2 s jump
        assert (after[-1][1] - after[0][1]) / 1000.0 == pytest.approx(after[-1][0] - after[0][0], abs=0.1)
        assert vehicle.truth.truth()["stalled"] > 1.8
    finally:
        vehicle.proc.send_signal(signal.SIGCONT)
        assert vehicle.stop() == 0
        sock.close()
# -- signing ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", [SimArduCopter, SimPX4])
def test_signing_setup_then_only_signed_frames_act(cls):
    from follower.links.mavlink.codec import Codec

    bench = Bench(cls)
    try:
        key = bytes(range(1, 33))
        ours = Codec(255, 190, key=key, timestamp=1_000_000)  # the companion's signing codec
        bench.send(bench.mav.setup_signing_encode(1, 1, list(key), 1_000_000))
        assert bench.vehicle.signing
        bench.run(1.1)
        sent = [m for _, m in bench.inbox]
        assert sent and all(m.get_msgbuf()[2] & mavlink.MAVLINK_IFLAG_SIGNED for m in sent)  # all signed now
        heard = ours.feed(b"".join(m.get_msgbuf() for m in sent), datagram=True)
        assert [m.get_type() for m in heard] == [m.get_type() for m in sent]  # ... with our key
        # An unsigned (or wrongly signed) arm changes nothing; a signed one arms.
        arm = bench.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        for frame in (bench.pack(arm), Codec(255, 190, key=bytes(32), timestamp=2_000_000).encode(arm)):
            bench.vehicle.receive(frame, bench.t)
        bench.run(0.05)
        assert not bench.vehicle.armed and bench.vehicle.unsigned == 2
        assert bench.vehicle.received["COMMAND_LONG"] == 0
        # Nor can an unsigned SETUP_SIGNING take the key away.
        bench.send(bench.mav.setup_signing_encode(1, 1, [0] * 32, 0))
        assert bench.vehicle.signing
        bench.vehicle.receive(ours.encode(arm), bench.t)
        bench.run(0.05)
        assert bench.vehicle.armed
        bench.vehicle.receive(ours.encode(bench.mav.setup_signing_encode(1, 1, [0] * 32, 0)), bench.t)
        assert not bench.vehicle.signing  # the key holder may switch it off
    finally:
        bench.close()
