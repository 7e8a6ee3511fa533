"""The MAVLink link: its pure parts (setpoint encoding, action steps), its transports on real loopback
sockets and pseudo-terminals, and the whole link against the simulated ArduPilot and PX4 vehicles."""

from __future__ import annotations

import asyncio
import math
import os
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.quaternion import Quaternion

from follower.config import MavlinkLink as MavlinkConfig
from follower.config import SupervisorSection
from follower.core.types import Control
from follower.links.mavlink import frames
from follower.links.mavlink.autopilots import PX4, ArduPilotCopter, Sequence, VehicleState
from follower.links.mavlink.codec import Codec, mavlink
from follower.links.mavlink.transport import Address, open_transport, parse_address
from tests.sockets import free_port

G = frames.GRAVITY
LOCALHOST = "127.0.0.1"


def config(**changes) -> MavlinkConfig:
    return MavlinkConfig(kind="mavlink", **changes)


ARDUPILOT_PARAMS = {"WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 150.0, "GUID_TIMEOUT": 3.0, "FS_GCS_ENABLE": 0.0}


def flying(**changes) -> VehicleState:
    state = VehicleState(
        target=(1, 1), mode="GUIDED_NOGPS", armed=True, landed_state=mavlink.MAV_LANDED_STATE_IN_AIR, yaw=0.3,
        position=np.array([0.0, 0.0, -1.2]), velocity=np.zeros(3), params=dict(ARDUPILOT_PARAMS),
    )  # fmt: skip
    for key, value in changes.items():
        setattr(state, key, value)
    return state


def attitude_of(message) -> tuple[float, float, float]:
    roll, pitch, yaw = Quaternion(list(message.q)).euler
    return float(roll), float(pitch), float(yaw)


# -- ArduPilot: attitude targets -------------------------------------------------------------------


def test_ardupilot_forward_and_left_tilt_signs():
    ap = ArduPilotCopter(config())
    m = ap.setpoint(Control(G * math.tan(0.1), 0.0, 0.0, 0.0), flying(), 10.0)
    assert m.get_type() == "SET_ATTITUDE_TARGET" and m.type_mask == 7
    assert (m.target_system, m.target_component) == (1, 1)
    assert attitude_of(m) == pytest.approx((0.0, -0.1, 0.3))  # nose down, heading held
    assert m.thrust == pytest.approx(0.5)
    m = ap.setpoint(Control(0.0, G * math.tan(0.05), 0.0, 0.0), flying(), 10.1)
    assert attitude_of(m)[:2] == pytest.approx((-0.05, 0.0))  # left in ours: negative FRD roll


def test_ardupilot_tilt_is_limited():
    ap = ArduPilotCopter(config(max_tilt_deg=10.0))
    roll, pitch, _ = attitude_of(ap.setpoint(Control(50.0, -50.0, 0.0, 0.0), flying(), 1.0))
    assert (roll, pitch) == pytest.approx((math.radians(10.0), -math.radians(10.0)))


@pytest.mark.parametrize(
    "vz, thrust", [(0.0, 0.5), (1.0, 0.7), (2.5, 1.0), (9.0, 1.0), (-0.75, 0.25), (-1.5, 0.0), (-5.0, 0.0)]
)
def test_ardupilot_thrust_is_a_climb_rate(vz, thrust):
    ap = ArduPilotCopter(config())
    assert ap.setpoint(Control(0.0, 0.0, vz, 0.0), flying(), 1.0).thrust == pytest.approx(thrust)


def test_ardupilot_yaw_reference_integrates_the_rate_and_stays_near_the_measured_yaw():
    ap = ArduPilotCopter(config(yaw_lead_deg=30.0))
    vehicle = flying(yaw=0.3)
    yaws = [attitude_of(ap.setpoint(Control(0.0, 0.0, 0.0, 0.5), vehicle, 1.0 + 0.1 * k))[2] for k in range(6)]
    # Counter-clockwise (ours) is a decreasing NED yaw: 0.05 rad per 0.1 s from the measured 0.3.
    assert yaws == pytest.approx([0.3, 0.25, 0.2, 0.15, 0.1, 0.05])
    for k in range(6, 40):  # the vehicle does not turn: the reference stops 30 degrees ahead of it
        yaw = attitude_of(ap.setpoint(Control(0.0, 0.0, 0.0, 0.5), vehicle, 1.0 + 0.1 * k))[2]
    assert yaw == pytest.approx(0.3 - math.radians(30.0))
    hover = ap.hover(vehicle, 5.0)
    assert attitude_of(hover) == pytest.approx((0.0, 0.0, 0.3 - math.radians(30.0)))  # level, yaw held
    assert hover.thrust == 0.5
    ap.leave_our_mode()  # a new flight in our mode starts from the measured yaw again
    assert attitude_of(ap.hover(vehicle, 6.0))[2] == pytest.approx(0.3)


def test_ardupilot_needs_attitude_to_build_a_setpoint():
    ap = ArduPilotCopter(config())
    assert ap.setpoint(Control(1.0, 0.0, 0.0, 0.0), flying(yaw=None), 1.0) is None
    assert ap.missing(flying(yaw=None))


def test_ardupilot_climb_rates_are_the_vehicles_own_speeds():
    ap = ArduPilotCopter(config())
    # Thrust is a climb rate against WPNAV_SPEED_UP / _DN as the vehicle reports them (cm/s), not a config's.
    assert ap.setpoint(Control(0.0, 0.0, 1.0, 0.0), flying(params={"WPNAV_SPEED_UP": 100.0, "WPNAV_SPEED_DN": 50.0}),
                       1.0).thrust == pytest.approx(1.0)
    unread = flying(params={})
    assert ap.setpoint(Control(0.0, 0.0, 1.0, 0.0), unread, 1.0) is None
    assert "WPNAV_SPEED_UP" in ap.missing(unread)


@pytest.mark.parametrize("params, landing_ok, words", [
    ({}, False, "not read"),
    ({"GUID_TIMEOUT": 10.0}, False, "GUID_TIMEOUT = 10 s"),
    ({"GUID_TIMEOUT": 0.4}, False, "not longer than link.deadman_ms"),
    ({"FS_GCS_ENABLE": 1.0}, False, "returns to launch"),
    ({"FS_GCS_ENABLE": 5.0}, False, "lands"),
    ({"FS_GCS_ENABLE": 5.0}, True, None),
    ({}, True, None),
])
def test_ardupilot_link_loss_hazards(params, landing_ok, words):
    ap = ArduPilotCopter(config(link_loss_landing_ok=landing_ok))
    vehicle = flying(params={**ARDUPILOT_PARAMS, **params} if params or landing_ok else {})
    hazard = ap.link_loss_hazard(vehicle)
    assert (hazard is None) if words is None else (words in hazard)


@pytest.mark.parametrize("action, rc, words", [
    (0, False, "COM_OBL_RC_ACT = 0 (Position mode): when our setpoints stop with no RC receiver it descends"),
    (0, True, None),  # a pilot takes over
    (1, False, "descends and lands"),
    (3, False, "flies home"),
    (4, False, "it lands"),
    (5, False, None),
    (6, False, "it falls"),
])
def test_px4_link_loss_hazards(action, rc, words):
    px4 = PX4(config(autopilot="px4"))
    vehicle = flying(mode="OFFBOARD", params={"COM_OBL_RC_ACT": float(action), "COM_OF_LOSS_T": 1.0}, rc_receiver=rc)
    hazard = px4.link_loss_hazard(vehicle)
    assert (hazard is None) if words is None else (words in hazard)
    assert "not read" in px4.link_loss_hazard(flying(params={}))
    too_short = flying(params={"COM_OBL_RC_ACT": 5.0, "COM_OF_LOSS_T": 0.3})
    assert "COM_OF_LOSS_T = 0.3 s is not longer" in px4.link_loss_hazard(too_short)


def test_px4_integer_parameters_are_read_bytewise():
    px4 = PX4(config(autopilot="px4"))
    import struct

    wire = struct.unpack("<f", struct.pack("<i", 5))[0]
    m = mavlink.MAVLink_param_value_message(b"COM_OBL_RC_ACT", wire, mavlink.MAV_PARAM_TYPE_INT32, 10, 1)
    assert px4.param_value(m) == 5.0
    m = mavlink.MAVLink_param_value_message(b"COM_OF_LOSS_T", 1.0, mavlink.MAV_PARAM_TYPE_REAL32, 10, 2)
    assert px4.param_value(m) == 1.0


# -- PX4: velocity targets ------------------------------------------------------------------------


def test_px4_setpoint_is_the_acceleration_as_feed_forward_beside_a_velocity_reference_in_ned():
    px4 = PX4(config(autopilot="px4", velocity_lead_mps=0.5))
    # Facing north (NED yaw 0), flying north at 1 m/s; forward 1 m/s^2, climb 0.5 m/s, turn left 0.4 rad/s.
    vehicle = flying(yaw=0.0, velocity=np.array([1.0, 0.0, 0.0]))
    m = px4.setpoint(Control(1.0, 0.0, 0.5, 0.4), vehicle, 1.0)
    assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert m.type_mask == 0x0507 and m.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
    assert (m.vx, m.vy, m.vz) == pytest.approx((1.0, 0.0, -0.5))  # the reference starts at the measured velocity
    assert (m.afx, m.afy) == pytest.approx((1.0, 0.0))
    assert m.yaw_rate == pytest.approx(-0.4)
    # The reference integrates the command (0.1 s at 1 m/s^2), whatever the vehicle made of it so far, and the
    # velocity sent leads the measured one by REFERENCE_GAIN times the reference's lead...
    assert px4.setpoint(Control(1.0, 0.0, 0.5, 0.4), vehicle, 1.1).vx == pytest.approx(1.0 + PX4.REFERENCE_GAIN * 0.1)
    # ...which never exceeds velocity_lead_mps.
    for k in range(2, 20):
        m = px4.setpoint(Control(1.0, 0.0, 0.0, 0.0), vehicle, 1.0 + 0.1 * k)
    assert m.vx == pytest.approx(1.0 + PX4.REFERENCE_GAIN * 0.5)
    # Facing east, standing still, accelerating left (north): after a pause the reference starts afresh.
    m = px4.setpoint(Control(0.0, 2.0, 0.0, 0.0), flying(yaw=math.pi / 2, velocity=np.zeros(3)), 5.0)
    assert (m.vx, m.vy, m.afx, m.afy) == pytest.approx((0.0, 0.0, 2.0, 0.0), abs=1e-12)


def test_px4_hovers_without_odometry():
    px4 = PX4(config(autopilot="px4"))
    m = px4.setpoint(Control(1.0, 1.0, 1.0, 1.0), flying(velocity=None), 1.0)
    assert (m.vx, m.vy, m.vz, m.yaw_rate) == (0.0, 0.0, 0.0, 0.0)
    assert px4.blind_hovers == 1


# -- operator actions as steps --------------------------------------------------------------------


def commands_of(messages) -> list[tuple]:
    return [(m.command, m.confirmation, m.param1, m.param2) for m in messages]


def test_ardupilot_takeoff_steps():
    ap = ArduPilotCopter(config(takeoff_altitude_m=1.2, takeoff_climb_mps=0.5))
    v = flying(mode="STABILIZE", armed=False, landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND, position=np.zeros(3))
    seq = ap.takeoff(v, 0.0)
    assert isinstance(seq, Sequence)
    commands, setpoints = seq.poll(v, 0.0)
    assert commands_of(commands) == [(mavlink.MAV_CMD_DO_SET_MODE, 0, 1.0, 20.0)] and setpoints == []
    assert seq.poll(v, 0.2) == ([], [])  # waits for the mode before asking again
    assert commands_of(seq.poll(v, 0.55)[0]) == [(mavlink.MAV_CMD_DO_SET_MODE, 1, 1.0, 20.0)]
    v.mode = "GUIDED_NOGPS"
    commands, _ = seq.poll(v, 0.6)
    assert commands_of(commands) == [(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0, 0.0)]
    v.armed = True
    commands, setpoints = seq.poll(v, 0.7)
    assert commands == [] and len(setpoints) == 1 and setpoints[0].thrust == pytest.approx(0.6)
    assert seq.streaming and seq.running
    v.position = np.array([0.0, 0.0, -1.25])
    assert seq.poll(v, 3.0) == ([], []) and seq.state == "done"


def test_a_refused_command_fails_the_action_with_the_vehicles_answer():
    ap = ArduPilotCopter(config())
    v = flying(mode="GUIDED_NOGPS", armed=False, landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND)
    seq = ap.arm(v, 0.0, True)
    seq.poll(v, 0.0)
    v.acks[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = (mavlink.MAV_RESULT_DENIED, 0.1)
    seq.poll(v, 0.2)
    assert seq.state == "failed" and "DENIED" in seq.message


def test_ardupilot_takeoff_needs_a_position():
    assert isinstance(ArduPilotCopter(config()).takeoff(flying(position=None), 0.0), str)


def test_px4_guided_streams_setpoints_before_asking_for_offboard():
    px4 = PX4(config(autopilot="px4"))
    v = flying(mode="LOITER")
    seq = px4.guided(v, 0.0)
    sent = []
    for k in range(30):  # 1.5 s at 20 Hz
        commands, setpoints = seq.poll(v, 0.05 * k)
        assert len(setpoints) == 1 and setpoints[0].type_mask == 0x0507
        sent += [(round(0.05 * k, 2), c.command, c.param1, c.param2, c.param3) for c in commands]
    assert sent[0][0] >= 1.0  # only after about a second of setpoints
    assert sent[0][1:] == (mavlink.MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0)
    v.mode = "OFFBOARD"
    seq.poll(v, 1.6)
    assert seq.state == "done"
    assert isinstance(px4.guided(flying(landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND), 0.0), str)
    # A landed PX4 reports OFFBOARD while disarmed: guided says to take off first.
    landed = flying(mode="OFFBOARD", armed=False, landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND)
    assert "take off first" in px4.guided(landed, 0.0)


def test_px4_takeoff_sets_the_altitude_arms_and_takes_off():
    px4 = PX4(config(autopilot="px4", takeoff_altitude_m=1.5))
    v = flying(mode="LOITER", armed=False, landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND, position=np.zeros(3))
    seq = px4.takeoff(v, 0.0)
    (param,), _ = seq.poll(v, 0.0)
    assert param.get_type() == "PARAM_SET" and param.param_id == "MIS_TAKEOFF_ALT" and param.param_value == 1.5
    v.params["MIS_TAKEOFF_ALT"] = 1.5
    (arm,), _ = seq.poll(v, 0.1)
    assert arm.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    v.armed = True
    (takeoff,), _ = seq.poll(v, 0.2)
    assert takeoff.command == mavlink.MAV_CMD_NAV_TAKEOFF and math.isnan(takeoff.param7)
    # PX4 boots in LOITER, the mode its take-off ends in, and says "takeoff" in EXTENDED_SYS_STATE before its
    # HEARTBEAT shows TAKEOFF: neither the mode nor that landed state says it is up.
    v.landed_state = mavlink.MAV_LANDED_STATE_TAKEOFF
    seq.poll(v, 1.0)
    assert seq.running
    v.landed_state, v.position = mavlink.MAV_LANDED_STATE_IN_AIR, np.array([0.0, 0.0, -0.5])
    seq.poll(v, 2.0)
    assert seq.running  # in the air, but not up yet
    v.position = np.array([0.0, 0.0, -1.4])
    seq.poll(v, 5.0)
    assert seq.state == "done"


def test_px4_takeoff_after_a_landing_first_leaves_offboard_for_hold():
    px4 = PX4(config(autopilot="px4"))
    v = flying(mode="OFFBOARD", armed=False, landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND, position=np.zeros(3))
    seq = px4.takeoff(v, 0.0)
    (mode,), _ = seq.poll(v, 0.0)
    assert (mode.command, mode.param2, mode.param3) == (mavlink.MAV_CMD_DO_SET_MODE, 4.0, 3.0)  # AUTO.LOITER
    v.mode = "LOITER"
    (param,), _ = seq.poll(v, 0.1)
    assert param.get_type() == "PARAM_SET"
    assert isinstance(px4.takeoff(flying(position=None), 0.0), str)  # no position: cannot tell it is up


def test_a_refusal_carries_the_vehicles_own_words():
    ap = ArduPilotCopter(config())
    v = flying(mode="LAND", armed=False, landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND)
    seq = ap.arm(v, 10.0, True)
    seq.poll(v, 10.0)
    from follower.core.io import VehicleMessage

    v.messages.append(VehicleMessage(10.05, "CRITICAL", "Arm: LAND mode not armable"))
    v.acks[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = (mavlink.MAV_RESULT_FAILED, 10.06)
    seq.poll(v, 10.1)
    assert seq.state == "failed"
    assert seq.message.endswith('COMPONENT_ARM_DISARM with FAILED ("Arm: LAND mode not armable")')


# -- transports -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, expected",
    [
        ("udpin:127.0.0.1:14550", Address("udpin", host="127.0.0.1", port=14550)),
        ("udp:0.0.0.0:14550", Address("udpin", host="0.0.0.0", port=14550)),
        ("udpout:localhost:14551", Address("udpout", host="localhost", port=14551)),
        ("tcp:127.0.0.1:5760", Address("tcp", host="127.0.0.1", port=5760)),
        ("/dev/ttyACM0", Address("serial", device="/dev/ttyACM0", baud=115200)),
        ("/dev/ttyUSB0,57600", Address("serial", device="/dev/ttyUSB0", baud=57600)),
        ("serial:/dev/ttyAMA0:921600", Address("serial", device="/dev/ttyAMA0", baud=921600)),
    ],
)
def test_addresses(text, expected):
    assert parse_address(text) == expected


@pytest.mark.parametrize(
    "text, words",
    [
        ("udpin:127.0.0.1", "HOST:PORT"),
        ("udpin:127.0.0.1:0", "1-65535"),
        ("udpin:127.0.0.1:99999", "1-65535"),
        ("tcp::5760", "HOST:PORT"),
        ("tcp:bad host!:5760", "host name"),
        ("http://127.0.0.1:80", "unknown kind"),
        ("/dev/ttyS0,12345", "serial speed"),
        ("serial:ttyS0", "path"),
        ("", "unknown kind"),
    ],
)
def test_malformed_addresses_are_a_clear_value_error(text, words):
    with pytest.raises(ValueError, match=words):
        parse_address(text)
    with pytest.raises(ValueError):
        from follower.links.mavlink.link import MavlinkLink

        MavlinkLink(config(address=text or "x"), _Clock())


class _Clock:
    def now(self) -> float:
        return time.monotonic()




class Received:
    def __init__(self):
        self.chunks: list[tuple[bytes, bool]] = []
        self.connects = 0
        self.event = asyncio.Event()

    def on_bytes(self, data: bytes, datagram: bool) -> bool:
        self.chunks.append((data, datagram))
        self.event.set()
        return data.startswith(b"valid")

    def on_connect(self) -> None:
        self.connects += 1

    async def wait(self, count: int, timeout: float = 2.0) -> None:
        async def _wait():
            while len(self.chunks) < count:
                self.event.clear()
                await self.event.wait()

        await asyncio.wait_for(_wait(), timeout)


async def _until(predicate, timeout: float = 2.0) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, "timed out"
        await asyncio.sleep(0.01)


def test_udpin_answers_the_vehicle_only_and_ignores_other_senders():
    async def main():
        got = Received()
        port = free_port(socket.SOCK_DGRAM)
        transport = open_transport(parse_address(f"udpin:{LOCALHOST}:{port}"), got.on_bytes, got.on_connect,
                                   peer_timeout=0.3)
        task = asyncio.ensure_future(transport.run())
        peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        peer.bind((LOCALHOST, 0))
        peer.settimeout(2.0)
        intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        intruder.bind((LOCALHOST, 0))
        intruder.setblocking(False)
        try:
            await _until(lambda: transport.connected)
            assert not transport.write(b"nobody yet")  # no peer until the vehicle speaks
            peer.sendto(b"junk", (LOCALHOST, port))
            await got.wait(1)
            assert not transport.write(b"still nobody")  # junk does not make a peer
            peer.sendto(b"valid hello", (LOCALHOST, port))
            await got.wait(2)
            assert got.chunks == [(b"junk", True), (b"valid hello", True)] and got.connects == 1
            assert transport.write(b"reply")
            assert peer.recvfrom(100)[0] == b"reply"
            # A hijack flood: valid-looking frames from another port are dropped unread, replies stay.
            for _ in range(50):
                intruder.sendto(b"valid hijack", (LOCALHOST, port))
                peer.sendto(b"valid vehicle", (LOCALHOST, port))
            await got.wait(52)
            await asyncio.sleep(0.05)
            assert all(data == b"valid vehicle" for data, _ in got.chunks[2:]) and len(got.chunks) == 52
            assert transport.write(b"still to the vehicle")
            assert peer.recvfrom(100)[0] == b"still to the vehicle"
            with pytest.raises(BlockingIOError):
                intruder.recv(100)
            counters = transport.counters()
            assert counters["spoofed"] == 50 and counters["write_drops"] == 2
            assert counters["peer"] == f"{LOCALHOST}:{peer.getsockname()[1]}"
            # The vehicle falls silent past peer_timeout: the next valid sender is the vehicle now.
            await asyncio.sleep(0.4)
            intruder.sendto(b"valid moved", (LOCALHOST, port))
            await got.wait(53)
            await _until(lambda: transport.counters()["peer_moves"] == 1)
            assert transport.write(b"to the new address")
            await asyncio.sleep(0.05)
            assert intruder.recv(100) == b"to the new address"
        finally:
            transport.close()
            peer.close()
            intruder.close()
            await asyncio.wait_for(task, 2.0)

    asyncio.run(main())


def test_udpin_on_a_taken_port_says_so_and_binds_once_it_is_free(caplog):
    async def main():
        got = Received()
        taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        taken.bind((LOCALHOST, 0))
        port = taken.getsockname()[1]
        transport = open_transport(parse_address(f"udpin:{LOCALHOST}:{port}"), got.on_bytes, got.on_connect)
        task = asyncio.ensure_future(transport.run())
        try:
            await _until(lambda: transport.fault is not None)
            assert transport.fault == f"MAVLink udpin:{LOCALHOST}:{port}: cannot bind: Address already in use"
            await asyncio.sleep(0.6)  # a few tries (0.25 s, then 0.5 s): still one line in the journal
            assert not task.done() and not transport.connected
            taken.close()
            await _until(lambda: transport.connected, timeout=3.0)
            assert transport.fault is None and got.connects == 1
        finally:
            taken.close()
            transport.close()
            await asyncio.wait_for(task, 2.0)

    with caplog.at_level("INFO", logger="follower.links.mavlink.transport"):
        asyncio.run(main())
    lines = [r for r in caplog.records if "cannot bind" in r.getMessage()]
    assert len(lines) == 1 and lines[0].exc_info is None and "retrying" in lines[0].getMessage()


def test_udpout_sends_and_hears_replies():
    async def main():
        got = Received()
        peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        peer.bind((LOCALHOST, 0))
        peer.settimeout(2.0)
        address = parse_address(f"udpout:{LOCALHOST}:{peer.getsockname()[1]}")
        transport = open_transport(address, got.on_bytes, got.on_connect)
        task = asyncio.ensure_future(transport.run())
        try:
            await _until(lambda: transport.connected)
            assert transport.write(b"ping")
            data, sender = peer.recvfrom(100)
            assert data == b"ping" and sender[0] == LOCALHOST
            peer.sendto(b"pong", sender)
            await got.wait(1)
            assert got.chunks == [(b"pong", True)]
        finally:
            transport.close()
            peer.close()
            await asyncio.wait_for(task, 2.0)

    asyncio.run(main())


def test_tcp_client_reconnects_with_backoff():
    async def main():
        got = Received()
        accepted: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []

        async def serve(reader, writer):
            accepted.append((reader, writer))

        server = await asyncio.start_server(serve, LOCALHOST, 0)
        port = server.sockets[0].getsockname()[1]
        transport = open_transport(parse_address(f"tcp:{LOCALHOST}:{port}"), got.on_bytes, got.on_connect)
        task = asyncio.ensure_future(transport.run())
        try:
            await _until(lambda: accepted and transport.connected)
            reader, writer = accepted[0]
            writer.write(b"abc")
            await writer.drain()
            await got.wait(1)
            assert got.chunks[0] == (b"abc", False)
            assert transport.write(b"xyz")
            assert await asyncio.wait_for(reader.readexactly(3), 2.0) == b"xyz"
            writer.close()  # the vehicle side drops the connection
            await _until(lambda: len(accepted) == 2 and transport.connected, timeout=5.0)
            assert transport.reconnects == 1 and got.connects == 2
            assert transport.write(b"again")
            assert await asyncio.wait_for(accepted[1][0].readexactly(5), 2.0) == b"again"
        finally:
            transport.close()
            server.close()
            await asyncio.wait_for(task, 3.0)

    asyncio.run(main())


def test_tcp_client_keeps_trying_while_nobody_listens():
    async def main():
        got = Received()
        port = free_port(socket.SOCK_STREAM)
        transport = open_transport(parse_address(f"tcp:{LOCALHOST}:{port}"), got.on_bytes, got.on_connect)
        task = asyncio.ensure_future(transport.run())
        await asyncio.sleep(0.4)
        assert not transport.connected and not transport.write(b"lost")
        server = await asyncio.start_server(lambda r, w: None, LOCALHOST, port)
        try:
            await _until(lambda: transport.connected, timeout=3.0)
        finally:
            transport.close()
            server.close()
            await asyncio.wait_for(task, 3.0)

    asyncio.run(main())


def test_serial_on_a_pseudo_terminal():
    async def main():
        got = Received()
        master, slave = os.openpty()
        path = os.ttyname(slave)
        transport = open_transport(parse_address(f"serial:{path}:57600"), got.on_bytes, got.on_connect)
        task = asyncio.ensure_future(transport.run())
        try:
            await _until(lambda: transport.connected)
            os.write(master, bytes(range(256)))
            await _until(lambda: sum(len(c) for c, _ in got.chunks) >= 256)
            assert b"".join(c for c, _ in got.chunks) == bytes(range(256))  # raw: no line discipline
            assert transport.write(b"\xfd\x00\n\r\x03")
            await asyncio.sleep(0.05)
            assert os.read(master, 100) == b"\xfd\x00\n\r\x03"
        finally:
            transport.close()
            await asyncio.wait_for(task, 3.0)
            os.close(master)
            os.close(slave)

    asyncio.run(main())


# -- the link against the simulated vehicles -------------------------------------------------------


class SimVehicle:
    """A simulated vehicle (world, protocol, side channel) on its own thread and event loop, so that a
    test can block the link's loop while the vehicle flies on and records what reaches it."""

    def __init__(self, protocol_cls, listen: str, *, start=(0.0, 0.0, 0.0, 0.7), seed: int = 0, **options):
        from follower.sim.vehicles.world import TruthClient

        self.protocol_cls, self.listen, self.start, self.seed = protocol_cls, listen, start, seed
        self.options = options  # for the protocol (e.g. signing_key)
        self.endpoint = f"tcp://{LOCALHOST}:{free_port(socket.SOCK_STREAM)}"
        self.client = TruthClient(self.endpoint, timeout=2.0)
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="sim-vehicle", daemon=True)

    def __enter__(self) -> "SimVehicle":
        self._thread.start()
        assert self._ready.wait(10.0), f"the simulated vehicle did not start: {self._error!r}"
        return self

    def __exit__(self, *exc) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5.0)
        assert not self._thread.is_alive()
        assert self._error is None, f"the simulated vehicle failed: {self._error!r}"

    def _main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # reported by __enter__ or the test
            self._error = exc
            self._ready.set()

    async def _serve(self) -> None:
        from follower.sim.drone import DroneParams
        from follower.sim.vehicles.world import VehicleWorld, serve_truth

        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        params = getattr(self.protocol_cls, "drone_params", DroneParams())  # the airframe the autopilot flies
        world = VehicleWorld(self.seed, start=self.start, params=params)
        protocol = self.protocol_cls(world, self.listen, **self.options)
        serving = (world.run(), protocol.run(), serve_truth(self.endpoint, world, protocol))
        tasks = [asyncio.ensure_future(c) for c in serving]
        self._ready.set()  # the protocol bound its socket when constructed
        await self._stop.wait()
        failed = [t.exception() for t in tasks if t.done() and not t.cancelled() and t.exception()]
        world.close()
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if failed:  # a part of the vehicle died during the test
            raise failed[0]

    def truth(self) -> dict:
        return self.client.truth()

    def pilot(self, mode: str) -> dict:
        return self.client.pilot(mode)


async def until(predicate, timeout: float, what: str, period: float = 0.01):
    """Poll `predicate` (on the link's loop) until it is truthy; fail naming `what` after `timeout` s."""
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        assert time.monotonic() < end, f"timed out after {timeout:g} s waiting for {what}"
        await asyncio.sleep(period)


async def stream(link, command, seconds: float, rate: float = 30.0) -> None:
    """The daemon's tick: send `command` at `rate` for `seconds`."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        link.send(np.asarray(command, dtype=np.float64), time.monotonic())
        await asyncio.sleep(1.0 / rate)


def in_yaw_frame(truth_before: dict, truth_after: dict) -> np.ndarray:
    """The displacement from before to after, in the yaw frame the vehicle had before."""
    delta = np.subtract(truth_after["position"], truth_before["position"])
    yaw = truth_before["yaw"]
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * delta[0] + s * delta[1], -s * delta[0] + c * delta[1], delta[2]])


def received(truth: dict, kind: str) -> int:
    return truth["received"].get(kind, 0)


def flood_packets(n: int, real: bytes, seed: int = 5) -> list[bytes]:
    """Malformed packets of every kind, and valid frames from an intruding system."""
    rng = np.random.default_rng(seed)
    intruder = Codec(77, 1)
    packets = []
    for k in range(n):
        kind = k % 5
        if kind == 0:
            packets.append(rng.integers(0, 256, int(rng.integers(1, 280))).astype(np.uint8).tobytes())
        elif kind == 1:
            bad = bytearray(real)
            bad[int(rng.integers(1, len(bad)))] ^= 0x10
            packets.append(bytes(bad))
        elif kind == 2:
            packets.append(real[: int(rng.integers(1, len(real)))])
        elif kind == 3:
            packets.append(bytes([0xFD, 0xFF]) + bytes(20))
        else:
            heartbeat = mavlink.MAVLink_heartbeat_message(2, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4, 3)
            packets.append(intruder.encode(heartbeat))
    return packets


async def check_signs(link, vehicle: SimVehicle) -> None:
    """Forward and left accelerate it forward and left along its heading; positive vz climbs; positive wz
    turns it counter-clockwise."""
    before = vehicle.truth()
    await stream(link, [1.0, 0.6, 0.5, 0.0], 0.8)
    after = vehicle.truth()
    dx, dy, dz = in_yaw_frame(before, after)
    assert dx > 0.08 and dy > 0.04 and dz > 0.2, (dx, dy, dz)
    assert after["tilt"][0] > 0.01 and after["tilt"][1] > 0.005, after["tilt"]  # leaning forward and left
    await stream(link, [0.0, 0.0, 0.0, 0.8], 0.8)
    turned = vehicle.truth()
    # 0.64 rad commanded; PX4 flies yaw rate at 0.87 with a 0.38 s lag, as PX4 SIH did
    assert math.remainder(turned["yaw"] - after["yaw"], 2 * math.pi) > 0.2


async def check_deadman_with_the_loop_blocked(link, vehicle: SimVehicle, setpoint_type: str) -> dict:
    """Commands stop and the event loop is stuck for 2 s: the dead-man thread streams hover at >= 10 Hz."""
    count = received(vehicle.truth(), setpoint_type)
    time.sleep(2.0)  # blocks the link's event loop (this test's loop)
    truth = vehicle.truth()
    assert received(truth, setpoint_type) - count >= 15  # 1.5 s past the 0.5 s dead-man, at >= 10 Hz
    assert abs(truth["velocity"][2]) < 0.15 and abs(truth["wz"]) < 0.1  # no climb, no turn
    await asyncio.sleep(0.2)  # the loop catches up with what arrived meanwhile
    h = link.health(time.monotonic())
    assert h.connection.value == "connected" and h.detail["deadman"] and h.detail["deadman_engaged"] >= 1
    return truth


def test_ardupilot_flight():
    from follower.links.mavlink.link import MavlinkLink
    from follower.sim.vehicles.ardupilot import SimArduCopter

    port = free_port(socket.SOCK_DGRAM)
    settings = config(address=f"udpin:{LOCALHOST}:{port}", autopilot="ardupilot", takeoff_climb_mps=1.0)
    link = MavlinkLink(settings, _Clock())

    async def main(vehicle: SimVehicle):
        task = asyncio.ensure_future(link.run())
        try:
            await fly(vehicle)
        finally:
            link.close()
            await asyncio.wait_for(task, 2.0)

    async def fly(vehicle: SimVehicle):
        now = time.monotonic
        # Connects, and asks for the telemetry ArduPilot does not send unasked.
        h = await until(lambda: (h := link.health(now())).connection.value == "connected" and h, 3.0, "a HEARTBEAT")
        assert (h.mode, h.armed, h.detail["autopilot"]) == ("STABILIZE", False, "ArduPilot")
        assert not h.accepts_commands and "STABILIZE" in h.reason
        sample = await until(link.latest, 3.0, "odometry")
        truth = vehicle.truth()
        assert sample.odometry.position == pytest.approx(truth["position"], abs=0.05)
        assert sample.odometry.yaw == pytest.approx(truth["yaw"], abs=0.02)
        assert sample.time <= sample.received < sample.time + 0.1
        await until(lambda: link.health(now()).airborne is False, 2.0, "EXTENDED_SYS_STATE")

        # Refused while not ours: nothing reaches the vehicle.
        link.send([1.0, 0.0, 0.0, 0.0], now())
        assert link.health(now()).detail["suppressed"] == 1
        ok, sentence = link.vehicle("emergency", now())
        assert not ok and "RC kill switch" in sentence
        ok, sentence = link.vehicle("disarm", now())
        assert ok, sentence

        # Takeoff: GUIDED_NOGPS, arm, climb to 1.2 m; then the dead-man holds it there.
        ok, sentence = link.vehicle("takeoff", now())
        assert ok, sentence
        assert not link.vehicle("guided", now())[0]  # one action at a time
        await until(lambda: (link.health(now()).detail["action"] or {}).get("state") == "done", 12.0, "the takeoff")
        truth = vehicle.truth()
        assert truth["mode"] == "GUIDED_NOGPS" and truth["armed"] and truth["position"][2] > 1.1
        assert received(truth, "SET_ATTITUDE_TARGET") > 20
        h = await until(lambda: (h := link.health(now())).accepts_commands and h, 2.0, "accepting commands")
        assert (h.mode, h.armed, h.airborne, h.reason) == ("GUIDED_NOGPS", True, True, "")
        assert h.detail["last_ack"]["result"] == "ACCEPTED"

        await check_signs(link, vehicle)
        truth = await check_deadman_with_the_loop_blocked(link, vehicle, "SET_ATTITUDE_TARGET")
        assert truth["setpoint"]["thrust"] == 0.5
        roll, pitch, _ = Quaternion(truth["setpoint"]["q"]).euler
        assert abs(roll) < 1e-6 and abs(pitch) < 1e-6
        assert np.abs(truth["tilt"]).max() < 0.03  # level

        # A flood of junk at the link's socket from another port: dropped unread, odometry keeps flowing,
        # replies still reach the vehicle.
        real = Codec(1, 1).encode(mavlink.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 0))
        packets = flood_packets(10_000, real)
        flooder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            times_seen, began = [], now()
            for k in range(0, len(packets), 250):  # 10k packets over about 0.6 s
                for packet in packets[k : k + 250]:
                    flooder.sendto(packet, (LOCALHOST, port))
                await asyncio.sleep(0.015)
                times_seen.append(link.latest().received)
            lasted = now() - began
        finally:
            flooder.close()
        await asyncio.sleep(0.2)
        h = link.health(now())
        assert h.connection.value == "connected" and h.accepts_commands
        assert now() - link.latest().received < 0.1
        # Odometry flowed throughout: it never went stale for the supervisor, and most of the vehicle's
        # 30 Hz came through (a slow 2-core machine saw 19 of 26 in 0.86 s).
        received_at = sorted(set(times_seen))
        gaps = np.diff([began, *received_at, began + lasted])
        assert gaps.max() < SupervisorSection().odometry_max_age_ms / 1000.0, gaps
        assert len(received_at) > 0.5 * min(len(times_seen), 30 * lasted)
        assert h.detail["transport"]["spoofed"] >= 8_000, h.detail["transport"]  # not the vehicle's address
        hovers = received(vehicle.truth(), "SET_ATTITUDE_TARGET")  # the dead-man's, while we were quiet
        await until(lambda: received(vehicle.truth(), "SET_ATTITUDE_TARGET") > hovers, 1.0, "our replies at the vehicle")

        # The pilot's mode switch takes the vehicle from us; our commands stop reaching it (how soon it
        # shows: test_ardupilot_reports_a_pilot_mode_switch_at_once).
        assert vehicle.pilot("LOITER")["ok"]
        h = await until(lambda: (h := link.health(now())) and not h.accepts_commands and h, 1.5, "the mode change")
        assert "switched away from GUIDED_NOGPS" in h.reason and h.mode == "LOITER"
        count = received(vehicle.truth(), "SET_ATTITUDE_TARGET")
        await stream(link, [1.0, 0.0, 0.0, 0.0], 0.5)
        assert received(vehicle.truth(), "SET_ATTITUDE_TARGET") == count
        assert vehicle.truth()["mode"] == "LOITER"  # never asked back
        assert not link.health(now()).detail["deadman"]

        # Landing (the supervisor calls land() on every tick): LAND is asked for once, and held.
        def landing():
            link.land(now())
            return vehicle.truth()["mode"] == "LAND"

        await until(landing, 2.0, "LAND", period=0.05)
        for _ in range(5):
            link.land(now())
            await asyncio.sleep(0.05)
        truth = vehicle.truth()
        assert truth["commands"].get(str(mavlink.MAV_CMD_DO_SET_MODE)) == 2  # takeoff's GUIDED_NOGPS, then LAND

    with SimVehicle(SimArduCopter, f"udpout:{LOCALHOST}:{port}") as vehicle:
        asyncio.run(main(vehicle))


def test_ardupilot_reports_a_pilot_mode_switch_at_once():
    from follower.links.mavlink.link import MavlinkLink
    from follower.sim.vehicles.ardupilot import SimArduCopter

    port = free_port(socket.SOCK_DGRAM)
    link = MavlinkLink(config(address=f"udpin:{LOCALHOST}:{port}"), _Clock())

    async def main(vehicle: SimVehicle):
        task = asyncio.ensure_future(link.run())
        try:
            await until(lambda: link.health(time.monotonic()).mode == "STABILIZE", 3.0, "a HEARTBEAT")
            delays = []
            for mode in ("ALT_HOLD", "STABILIZE"):  # a 1 Hz heartbeat passes both by luck 1 time in 100
                assert vehicle.pilot(mode)["ok"]
                switched = time.monotonic()
                await until(lambda: link.health(time.monotonic()).mode == mode, 1.5, mode)
                delays.append(time.monotonic() - switched)
            assert max(delays) < 0.1, f"the pilot's mode changes took {delays} s to show"
        finally:
            link.close()
            await asyncio.wait_for(task, 2.0)

    with SimVehicle(SimArduCopter, f"udpout:{LOCALHOST}:{port}") as vehicle:
        asyncio.run(main(vehicle))


def test_px4_flight():
    from follower.links.mavlink.link import MavlinkLink
    from follower.sim.vehicles.px4 import SimPX4

    port = free_port(socket.SOCK_DGRAM)
    link = MavlinkLink(config(address=f"udpout:{LOCALHOST}:{port}", autopilot="px4", takeoff_altitude_m=1.2), _Clock())

    async def main(vehicle: SimVehicle):
        task = asyncio.ensure_future(link.run())
        try:
            await fly(vehicle)
        finally:
            link.close()
            await asyncio.wait_for(task, 2.0)

    async def fly(vehicle: SimVehicle):
        now = time.monotonic
        h = await until(lambda: (h := link.health(now())).connection.value == "connected" and h, 3.0, "a HEARTBEAT")
        assert (h.mode, h.armed, h.detail["autopilot"]) == ("LOITER", False, "PX4")  # PX4 SIH boots in Hold
        await until(link.latest, 3.0, "odometry")
        await until(lambda: link.health(now()).airborne is False, 2.0, "EXTENDED_SYS_STATE")
        ok, sentence = link.vehicle("guided", now())
        assert not ok and "take off first" in sentence

        # Takeoff: MIS_TAKEOFF_ALT, arm, MAV_CMD_NAV_TAKEOFF; PX4 climbs, then holds in LOITER.
        ok, sentence = link.vehicle("takeoff", now())
        assert ok, sentence
        await until(lambda: (link.health(now()).detail["action"] or {}).get("state") == "done", 10.0, "the takeoff")
        truth = vehicle.truth()
        assert truth["params"]["MIS_TAKEOFF_ALT"] == pytest.approx(1.2)
        assert truth["mode"] == "LOITER" and truth["position"][2] == pytest.approx(1.2, abs=0.2)
        h = link.health(now())
        assert not h.accepts_commands and "not OFFBOARD" in h.reason

        # Guided: setpoints for about a second, then OFFBOARD.
        ok, sentence = link.vehicle("guided", now())
        assert ok, sentence
        await until(lambda: link.health(now()).accepts_commands, 4.0, "OFFBOARD")
        truth = vehicle.truth()
        assert truth["mode"] == "OFFBOARD" and received(truth, "SET_POSITION_TARGET_LOCAL_NED") >= 15

        await check_signs(link, vehicle)
        truth = await check_deadman_with_the_loop_blocked(link, vehicle, "SET_POSITION_TARGET_LOCAL_NED")
        assert truth["mode"] == "OFFBOARD"  # the hover stream kept PX4 from its offboard-loss failsafe
        setpoint = truth["setpoint"]
        assert setpoint["type_mask"] == 0x0507 and (setpoint["vx"], setpoint["vy"], setpoint["vz"]) == (0.0, 0.0, 0.0)
        assert setpoint["yaw_rate"] == 0.0

        # The pilot's switch. PX4 reports modes only in its 1 Hz HEARTBEAT (it refuses a faster one).
        assert vehicle.pilot("POSCTL")["ok"]
        h = await until(lambda: (h := link.health(now())) and not h.accepts_commands and h, 1.5, "the mode change")
        assert "switched away from OFFBOARD" in h.reason and h.mode == "POSCTL"
        count = received(vehicle.truth(), "SET_POSITION_TARGET_LOCAL_NED")
        await stream(link, [1.0, 0.0, 0.0, 0.0], 0.5)
        assert received(vehicle.truth(), "SET_POSITION_TARGET_LOCAL_NED") == count
        assert vehicle.truth()["mode"] == "POSCTL"  # never asked back

        link.land(now())
        await until(lambda: vehicle.truth()["mode"] == "LAND", 2.0, "LAND")
        assert vehicle.truth()["commands"].get(str(mavlink.MAV_CMD_NAV_LAND)) == 1

        # Landed and disarmed, PX4 is back in the mode its pilot chose (POSCTL); takeoff leaves it for Hold.
        await until(lambda: link.health(now()).armed is False, 10.0, "disarmed after the landing")
        ok, sentence = link.vehicle("guided", now())
        assert not ok and "take off first" in sentence
        ok, sentence = link.vehicle("takeoff", now())
        assert ok and sentence.startswith("takeoff started: switch to LOITER, then"), sentence
        await until(lambda: (link.health(now()).detail["action"] or {}).get("state") == "done", 10.0, "the takeoff")
        assert vehicle.truth()["position"][2] > 1.0 and link.health(now()).airborne

    with SimVehicle(SimPX4, f"udpin:{LOCALHOST}:{port}") as vehicle:
        asyncio.run(main(vehicle))


def test_a_vehicle_of_another_autopilot_than_configured_is_never_commanded():
    from follower.core.io import Link
    from follower.links.mavlink.link import MavlinkLink
    from follower.sim.vehicles.ardupilot import SimArduCopter

    port = free_port(socket.SOCK_DGRAM)
    link = MavlinkLink(config(address=f"udpin:{LOCALHOST}:{port}", autopilot="px4"), _Clock())
    assert isinstance(link, Link)

    async def main(vehicle: SimVehicle):
        task = asyncio.ensure_future(link.run())
        now = time.monotonic
        h = await until(lambda: (h := link.health(now())).connection.value == "connected" and h, 3.0, "a HEARTBEAT")
        assert h.detail["autopilot"] == "ArduPilot" and h.mode == "STABILIZE"
        assert "configuration says 'px4'" in h.reason and not h.accepts_commands
        for action in ("arm", "takeoff", "guided"):
            ok, sentence = link.vehicle(action, now())
            assert not ok and "configuration says 'px4'" in sentence
        ok, sentence = link.vehicle("fly away", now())
        assert not ok and sentence == "unknown action 'fly away': one of arm, disarm, takeoff, guided, emergency"
        for _ in range(10):
            link.send([1.0, 0.0, 0.0, 0.0], now())
            link.hover(now())
            link.land(now())
            await asyncio.sleep(0.05)
        truth = vehicle.truth()
        assert not any(kind.startswith("SET_") for kind in truth["received"]), truth["received"]
        # telemetry and its firmware version only
        assert truth["commands"].keys() <= {str(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL), str(mavlink.MAV_CMD_REQUEST_MESSAGE)}
        assert link.latest() is not None  # odometry still flows: the operator can see the vehicle
        link.close()
        link.close()  # idempotent
        await asyncio.wait_for(task, 2.0)
        await asyncio.wait_for(link.run(), 1.0)  # a closed link's run() returns at once

    with SimVehicle(SimArduCopter, f"udpout:{LOCALHOST}:{port}") as vehicle:
        asyncio.run(main(vehicle))


def test_health_before_any_vehicle():
    from follower.links.mavlink.link import MavlinkLink

    link = MavlinkLink(config(address=f"udpin:{LOCALHOST}:{free_port(socket.SOCK_DGRAM)}"), _Clock())
    h = link.health(time.monotonic())
    assert h.connection.value == "connecting" and not h.accepts_commands and "no HEARTBEAT" in h.reason
    assert link.latest() is None
    assert link.vehicle("arm", time.monotonic()) == (False, "arm refused: the vehicle is not connected")
    link.send([0.0, 0.0, 0.0, 0.0], time.monotonic())
    assert link.health(time.monotonic()).detail["suppressed"] == 1
    link.close()


def test_a_step_that_times_out_says_what_the_vehicle_last_answered():
    px4 = PX4(config(autopilot="px4"))
    v = flying(mode="POSCTL", armed=False, landed_state=mavlink.MAV_LANDED_STATE_ON_GROUND)
    seq = px4.arm(v, 0.0, True)
    tries = 0
    for k in range(80):  # 4 s at 20 Hz; the vehicle keeps saying "not now"
        commands, _ = seq.poll(v, 0.05 * k)
        tries += len(commands)
        v.acks[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, 0.05 * k)
    assert seq.state == "failed" and "TEMPORARILY_REJECTED" in seq.message and "3 s" in seq.message
    assert 5 <= tries <= 7  # asked again every 0.5 s: a temporary refusal is worth retrying


# -- PX4's delivered acceleration, on a simulated PX4 that responds as PX4 SIH did -------------------


class PX4Bench:
    """The simulated PX4 in this process on a virtual clock, fed by our PX4 setpoint builder from the
    telemetry it streams at 30 Hz (what the link would know), airborne in OFFBOARD at about 1.5 m."""

    def __init__(self, **options):
        from follower.sim.vehicles.px4 import SimPX4
        from follower.sim.vehicles.world import VehicleWorld

        self.world = VehicleWorld(0, params=SimPX4.drone_params)
        self.vehicle = SimPX4(self.world, "udpin:127.0.0.1:0", **options)
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.state = flying(mode="OFFBOARD", params={})
        self.px4 = PX4(config(autopilot="px4"))
        self.t = 0.0
        for msgid in (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
            self.send(command_long_of(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 1e6 / 30.0))
        climb = lambda: self.px4._target(self.state, self.t, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0), 0.0)  # noqa: E731
        self.run(1.0, climb)
        self.send(command_long_of(mavlink.MAV_CMD_DO_SET_MODE, 1, 6))
        self.send(command_long_of(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        self.run(1.5, climb)
        self.run(2.0, lambda: self.px4.hover(self.state, self.t))
        assert self.vehicle.mode == "OFFBOARD" and self.world.truth()["position"][2] > 1.0

    def send(self, message) -> None:
        data = message.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.vehicle.receive(data, self.t)

    def run(self, seconds: float, setpoint, dt: float = 0.005) -> None:
        """Advance `seconds`, sending setpoint() at 30 Hz; the vehicle's telemetry updates self.state."""
        parser = mavlink.MAVLink(None)
        next_send = self.t
        for _ in range(int(round(seconds / dt))):
            if self.t >= next_send - 1e-9:
                self.send(setpoint())
                next_send += 1.0 / 30.0
            self.t = round(self.t + dt, 9)
            self.world.step_to(self.t)
            self.vehicle.update(self.t)
            for data in self.vehicle.outgoing(self.t):
                for m in parser.parse_buffer(data) or []:
                    if m.get_type() == "ATTITUDE":
                        self.state.yaw = m.yaw
                    elif m.get_type() == "LOCAL_POSITION_NED":
                        self.state.velocity = np.array([m.vx, m.vy, m.vz])

    def achieved(self, u, setpoint=None, seconds: float = 2.0) -> np.ndarray:
        """The yaw-frame acceleration (ax, ay) achieved on average over `seconds` of holding command u."""
        build = setpoint or (lambda: self.px4.setpoint(Control.from_array(u), self.state, self.t))
        before = self.world.truth()
        self.run(seconds, build)
        after = self.world.truth()
        yaw = before["yaw"]
        dv = np.array(after["velocity"][:2]) - np.array(before["velocity"][:2])
        c, s = math.cos(yaw), math.sin(yaw)
        accel = np.array([c * dv[0] + s * dv[1], -s * dv[0] + c * dv[1]]) / seconds
        self.run(3.0, lambda: self.px4.hover(self.state, self.t))  # stop before the next one
        return accel


def command_long_of(command: int, *params: float):
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(1, 1, command, 0, *p)


def test_px4_delivers_the_commanded_acceleration_where_a_velocity_setpoint_alone_gives_under_half():
    bench = PX4Bench()
    for u in ([1.0, 0.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0]):
        axis = 0 if u[0] else 1
        ratio = bench.achieved(u)[axis] / u[axis]
        assert ratio >= 0.85, (u, ratio)

    def velocity_only(u):  # what the link sent before: v + a * tau as a velocity setpoint, nothing else
        def build():
            v_enu = frames.ned_to_enu(bench.state.velocity)
            target = frames.velocity_target_ned(v_enu, u[:2], frames.yaw_ned_to_enu(bench.state.yaw), 0.5, 0.0)
            return mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x05C7, 0, 0, 0, *target, 0, 0, 0, 0, 0)
        return build

    # As PX4 SIH flew it: 0.34-0.49 of the command.
    ratio = bench.achieved(None, velocity_only([1.0, 0.0]))[0]
    assert 0.3 < ratio < 0.55, ratio


@pytest.mark.slow
def test_ten_px4_takeoffs_from_boot_report_done_only_when_airborne():
    # PX4 boots in LOITER, where its take-off ends, and says "takeoff" in EXTENDED_SYS_STATE before its 1 Hz
    # HEARTBEAT shows TAKEOFF: "airborne and LOITER" matched on the ground in 2 of 5 real take-offs.
    from follower.links.mavlink.link import MavlinkLink
    from follower.sim.vehicles.px4 import SimPX4

    heights = []
    for boot in range(10):
        port = free_port(socket.SOCK_DGRAM)
        link = MavlinkLink(config(address=f"udpout:{LOCALHOST}:{port}", autopilot="px4", takeoff_altitude_m=0.5),
                           _Clock())

        async def main(vehicle: SimVehicle):
            task = asyncio.ensure_future(link.run())
            now = time.monotonic
            try:
                await until(lambda: link.latest() and link.health(now()).airborne is False, 3.0, "telemetry")
                ok, sentence = link.vehicle("takeoff", now())
                assert ok, sentence
                await until(lambda: (link.health(now()).detail["action"] or {}).get("state") == "done", 10.0,
                            "the takeoff")
                truth = vehicle.truth()
                heights.append(truth["position"][2])
                assert not truth["on_ground"] and truth["position"][2] >= 0.4, (boot, truth["position"], truth["mode"])
            finally:
                link.close()
                await asyncio.wait_for(task, 2.0)

        with SimVehicle(SimPX4, f"udpin:{LOCALHOST}:{port}", seed=boot) as vehicle:
            asyncio.run(main(vehicle))
    assert len(heights) == 10
# -- forged odometry, bounded setpoints, the port taken (the link fed bytes directly) ----------------


class _FixedClock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def now(self) -> float:
        return self.t


def px4_in_offboard(**changes):
    """A PX4 link (not run) that has heard a flying PX4 in OFFBOARD, and the vehicle's encoder."""
    from follower.links.mavlink.link import MavlinkLink

    clock = _FixedClock()
    link = MavlinkLink(config(address=f"udpin:{LOCALHOST}:{free_port(socket.SOCK_DGRAM)}", autopilot="px4",
                              **changes), clock)
    far = Codec(1, 1)
    _, main, sub = mavlink_px4_offboard()
    armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    custom = (main << 16) | (sub << 24)
    link._on_bytes(far.encode(mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, armed, custom, mavlink.MAV_STATE_ACTIVE, 3)), True)
    link._on_bytes(far.encode(mavlink.MAVLink_extended_sys_state_message(0, mavlink.MAV_LANDED_STATE_IN_AIR)), True)
    link._on_bytes(far.encode(mavlink.MAVLink_attitude_message(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)), True)
    return link, far, clock


def mavlink_px4_offboard():
    from follower.links.mavlink.codec import mavutil

    return mavutil.px4_map["OFFBOARD"]


def local_position(far: Codec, ms: int, velocity, position=(0.0, 0.0, -1.2)) -> bytes:
    return far.encode(mavlink.MAVLink_local_position_ned_message(ms, *position, *velocity))


@pytest.mark.parametrize("forged", [1e30, 40.0])
def test_forged_odometry_is_flagged_and_never_reaches_a_setpoint(forged):
    link, far, clock = px4_in_offboard()
    try:
        for k in range(10):  # hovering, then flying north at 0.5 m/s
            clock.t += 1 / 30
            link._on_bytes(local_position(far, 1000 + 33 * k, (0.5 if k >= 5 else 0.0, 0.0, 0.0)), True)
        assert link.health(clock.t).accepts_commands and link.latest().implausible is None
        clock.t += 1 / 30
        link._on_bytes(local_position(far, 1400, (forged, 0.0, 0.0)), True)
        sample = link.latest()
        assert sample.implausible and "beyond 10 m/s" in sample.implausible  # the supervisor's fault
        sent = link.send([1.0, 0.0, 0.0, 0.0], clock.t)  # the reference starts at the last plausible velocity
        assert sent["type"] == "SET_POSITION_TARGET_LOCAL_NED"
        assert (sent["vx"], sent["vy"], sent["vz"], sent["afx"]) == pytest.approx((0.5, 0.0, 0.0, 1.0))
        h = link.health(clock.t)
        assert h.detail["implausible"] == 1 and "beyond" in h.detail["last_implausible"]
    finally:
        link.close()


def test_every_px4_velocity_setpoint_is_bounded():
    link, far, clock = px4_in_offboard(max_velocity_mps=3.0)
    try:
        for k in range(20):
            clock.t += 1 / 30
            link._on_bytes(local_position(far, 1000 + 33 * k, (2.9, 0.0, 0.0), (2.9 * k / 30, 0.0, -1.2)), True)
        for _ in range(10):  # a third of a second of accelerating north-west: the reference leads 2.9 m/s
            clock.t += 1 / 30
            sent = link.send([1.0, 1.0, 4.0, 0.0], clock.t)  # climbing 4 m/s
        assert math.hypot(sent["vx"], sent["vy"]) == pytest.approx(3.0) and sent["vz"] == -3.0
        assert sent["vy"] < 0.0 < sent["vx"]  # the direction kept
        assert link.hover(clock.t)["vx"] == 0.0
        assert link.health(clock.t).detail["bounded"] >= 1
    finally:
        link.close()


def test_a_taken_link_port_is_a_clear_reason_and_the_link_keeps_trying():
    from follower.links.mavlink.link import MavlinkLink

    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind((LOCALHOST, 0))
    port = taken.getsockname()[1]
    link = MavlinkLink(config(address=f"udpin:{LOCALHOST}:{port}"), _Clock())

    async def main():
        task = asyncio.ensure_future(link.run())
        try:
            await _until(lambda: "cannot bind" in link.health(time.monotonic()).reason)
            h = link.health(time.monotonic())
            assert h.connection.value == "connecting" and not task.done()
            assert h.reason == f"MAVLink udpin:{LOCALHOST}:{port}: cannot bind: Address already in use"
            taken.close()
            await _until(lambda: link.health(time.monotonic()).reason == "no HEARTBEAT from the vehicle yet", 3.0)
        finally:
            link.close()
            await asyncio.wait_for(task, 2.0)

    try:
        asyncio.run(main())
    finally:
        taken.close()


def test_an_implausible_sample_from_the_future_does_not_hold_back_the_genuine_ones():
    link, far, clock = px4_in_offboard()
    try:
        for k in range(5):
            clock.t += 1 / 30
            link._on_bytes(local_position(far, 1000 + 33 * k, (0.0, 0.0, 0.0)), True)
        link._on_bytes(local_position(far, 1170, (40.0, 0.0, 0.0)), True)  # implausible, and newer
        assert link.latest().implausible
        clock.t += 1 / 30
        link._on_bytes(local_position(far, 1166, (0.0, 0.0, 0.0)), True)  # genuine, measured just before it
        assert link.latest().implausible is None and link.health(clock.t).detail["reordered"] == 0
    finally:
        link.close()


def test_the_run_tasks_repeats_share_one_rule_at_most_once_a_period_per_key():
    from follower.links.mavlink.link import Every

    every = Every()
    assert every.due(("stream", 30), 0.0, 1.0) and not every.due(("stream", 30), 0.99, 1.0)
    assert every.due(("stream", 32), 0.99, 1.0)  # each key on its own
    assert every.due(("stream", 30), 1.0, 1.0) and every.due(("heartbeat",), 1.0, 1.0)
    every.forget("stream")  # a new connection: ask for every stream again at once
    assert every.due(("stream", 30), 1.01, 1.0) and not every.due(("heartbeat",), 1.01, 1.0)
