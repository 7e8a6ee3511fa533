"""The sans-IO MAVLink codec (real pymavlink bytes, hostile input) and the frame conversions."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.generator.mavcrc import x25crc
from pymavlink.quaternion import Quaternion

from follower.core.types import world_to_yaw
from follower.links.mavlink import frames
from follower.links.mavlink.codec import Codec, mavlink
from follower.links.mavlink.timesync import VehicleTime

VEHICLE = (1, 1)
PACKER = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # pymavlink itself, for frames Codec never sends


def vehicle_codec(system: int = 1, component: int = 1) -> Codec:
    """The far end: a codec speaking as an autopilot (we only use its encoder)."""
    return Codec(system, component)


def heartbeat(autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, kind=mavlink.MAV_TYPE_QUADROTOR):
    return mavlink.MAVLink_heartbeat_message(kind, autopilot, 0, 0, mavlink.MAV_STATE_STANDBY, 3)


def attitude(ms: int, yaw: float = 0.25):
    return mavlink.MAVLink_attitude_message(ms, 0.01, -0.02, yaw, 0.0, 0.0, 0.0)


def bound_codec() -> tuple[Codec, Codec]:
    ours, far = Codec(255), vehicle_codec()
    assert len(ours.feed(far.encode(heartbeat()), datagram=True)) == 1
    assert ours.vehicle == VEHICLE
    return ours, far


def frame_v2(msgid: int, payload: bytes, *, crc_extra: int | None = None, flags: int = 0) -> bytes:
    """A MAVLink 2 frame built by hand (for the cases pymavlink would never produce)."""
    header = bytes([0xFD, len(payload), flags, 0, 0, 1, 1, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16])
    crc = x25crc(header[1:] + payload)
    if crc_extra is not None:
        crc.accumulate(bytes([crc_extra]))
    return header + payload + crc.crc.to_bytes(2, "little")


def times(messages) -> list[int]:
    return [m.time_boot_ms for m in messages if m.get_type() == "ATTITUDE"]


# -- round trips ----------------------------------------------------------------------------------


def test_encode_decode_round_trip_with_our_ids_and_sequence_numbers():
    ours, far = bound_codec()
    sent = [attitude(10 * k, yaw=0.1 * k) for k in range(300)]
    got = ours.feed(b"".join(far.encode(m) for m in sent), datagram=True)
    assert times(got) == [10 * k for k in range(300)]
    assert got[7].yaw == pytest.approx(0.7)
    assert [m.get_seq() for m in got[:3]] == [1, 2, 3]  # the far end's heartbeat took 0
    assert got[255].get_seq() == 0  # wraps at 256

    command = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    data = ours.encode(command)
    receiver = mavlink.MAVLink(None)
    decoded = receiver.parse_buffer(data)[0]
    assert decoded.get_type() == "COMMAND_LONG" and decoded.param1 == 1.0
    assert (decoded.get_srcSystem(), decoded.get_srcComponent()) == (255, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
    assert data[0] == 0xFD  # MAVLink 2
    assert ours.encode(command)[4] == decoded.get_seq() + 1
    assert ours.counters()["sent"] == 2 and ours.counters()["frames"] == 301


def test_the_vehicle_is_configured_never_bound_by_whoever_speaks_first():
    ours = Codec(255, vehicle=(1, 1))
    far, spoof, gcs = vehicle_codec(1), vehicle_codec(42), vehicle_codec(200, 190)
    # A first-bind spoof: system 42 claims to be an autopilot before the vehicle speaks. It binds nothing.
    for _ in range(3):
        assert ours.feed(spoof.encode(heartbeat(autopilot=mavlink.MAV_AUTOPILOT_PX4)), datagram=True) == []
    assert ours.vehicle == (1, 1)
    assert len(ours.feed(far.encode(attitude(1)), datagram=True)) == 1  # the vehicle, heartbeat or not
    assert ours.feed(gcs.encode(heartbeat(autopilot=mavlink.MAV_AUTOPILOT_INVALID, kind=mavlink.MAV_TYPE_GCS))) == []
    gimbal = vehicle_codec(1, mavlink.MAV_COMP_ID_GIMBAL)
    assert len(ours.feed(gimbal.encode(attitude(3)))) == 1  # same system: the link sorts components
    assert ours.dropped["other_system"] == 4
    assert len(Codec(255, vehicle=(42, 1)).feed(spoof.encode(attitude(4)))) == 1  # another vehicle, configured


# -- signing --------------------------------------------------------------------------------------

KEY = bytes(range(32))


def signed_pair(key: bytes = KEY, stamp: int = 10_000_000) -> tuple[Codec, Codec]:
    """(ours, the vehicle's): each hears the other."""
    far = Codec(1, 1, vehicle=(255, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER), key=key, timestamp=stamp)
    return Codec(255, key=key, timestamp=stamp), far


def test_signed_frames_round_trip_and_unsigned_or_forged_ones_are_dropped():
    ours, far = signed_pair()
    assert ours.signing and not Codec(255).signing
    data = ours.encode(heartbeat())
    assert data[2] & mavlink.MAVLINK_IFLAG_SIGNED and len(data) == len(Codec(255).encode(heartbeat())) + 13
    assert len(far.feed(data, datagram=True)) == 1  # the far end checks our signature
    assert len(ours.feed(far.encode(attitude(1)), datagram=True)) == 1
    unsigned = vehicle_codec().encode(attitude(2))
    _, other_key = signed_pair(bytes(32))
    forged = other_key.encode(attitude(3))
    flipped = bytearray(far.encode(attitude(4)))
    flipped[-1] ^= 1  # a valid checksum (it does not cover the signature), a broken signature
    assert ours.feed(unsigned + forged + bytes(flipped), datagram=True) == []
    assert (ours.dropped["unsigned"], ours.dropped["bad_signature"]) == (1, 2)
    assert times(ours.feed(far.encode(attitude(5)), datagram=True)) == [5]  # neighbours unharmed


def test_a_replayed_signed_frame_is_dropped():
    ours, far = signed_pair()
    frame = far.encode(attitude(1))
    assert len(ours.feed(frame, datagram=True)) == 1
    assert ours.feed(frame, datagram=True) == []
    assert ours.dropped["replayed"] == 1


def test_a_forged_frame_with_a_far_future_timestamp_does_not_lock_the_vehicle_out():
    """pymavlink's own check records a stream's timestamp before checking the signature; ours does not."""
    ours, far = signed_pair()
    _, forger = signed_pair(bytes(32), stamp=2**47)
    assert ours.feed(forger.encode(attitude(1)), datagram=True) == []  # same stream (link 0, system 1, comp 1)
    assert times(ours.feed(far.encode(attitude(2)), datagram=True)) == [2]


def test_a_new_stream_more_than_a_minute_behind_our_clock_is_a_replay():
    ours, _ = signed_pair(stamp=100_000_000)
    _, old = signed_pair(stamp=100_000_000 - 6_000_001)
    assert ours.feed(old.encode(attitude(1)), datagram=True) == [] and ours.dropped["replayed"] == 1
    with pytest.raises(ValueError, match="32 bytes"):
        Codec(255, key=b"short")


# -- malformed input: dropped, counted, neighbours intact -----------------------------------------


def around(ours: Codec, far: Codec, bad: bytes, *, datagram: bool) -> list[int]:
    """Feed valid, bad, valid (one datagram or one stream chunk each) and return the valid ones' times.

    On a stream, a start byte in the bad bytes may announce a frame longer than what follows; the frames
    behind it come out once that many bytes have arrived (at most 280), so more traffic follows there."""
    chunks = [far.encode(attitude(1)), bad, far.encode(attitude(2))]
    if not datagram:
        chunks += [far.encode(attitude(1000 + k)) for k in range(10)]
    got = []
    for chunk in chunks:
        got += ours.feed(chunk, datagram=datagram)
    return [t for t in times(got) if t < 1000]


@pytest.mark.parametrize("datagram", [True, False], ids=["datagrams", "stream"])
def test_truncated_frame(datagram):
    ours, far = bound_codec()
    assert around(ours, far, far.encode(attitude(99))[:-5], datagram=datagram) == [1, 2]
    key = "truncated" if datagram else "crc"  # on a stream the cut frame swallows the next one's start
    assert ours.dropped[key] == 1


@pytest.mark.parametrize("datagram", [True, False], ids=["datagrams", "stream"])
def test_bad_checksum(datagram):
    ours, far = bound_codec()
    bad = bytearray(far.encode(attitude(99)))
    bad[12] ^= 0x40
    assert around(ours, far, bytes(bad), datagram=datagram) == [1, 2]
    assert ours.dropped["crc"] == 1


@pytest.mark.parametrize("datagram", [True, False], ids=["datagrams", "stream"])
def test_wrong_length_field_without_matching_checksum(datagram):
    ours, far = bound_codec()
    for wrong in (3, 27, 200):
        bad = bytearray(far.encode(attitude(99)))
        bad[1] = wrong
        before = sum(ours.dropped.values())
        assert around(ours, far, bytes(bad), datagram=datagram) == [1, 2]
        assert sum(ours.dropped.values()) > before


def test_length_beyond_the_message_with_a_valid_checksum_is_refused():
    ours, far = bound_codec()
    m = attitude(99)
    payload = bytes(m.pack(PACKER)[10:-2]) + b"\x07" * 20  # beyond the 28 bytes of ATTITUDE
    bad = frame_v2(mavlink.MAVLINK_MSG_ID_ATTITUDE, payload, crc_extra=m.crc_extra)
    assert around(ours, far, bad, datagram=True) == [1, 2]
    assert ours.dropped["length"] == 1


def test_unknown_message_id():
    ours, far = bound_codec()
    assert 0xABCDE not in mavlink.mavlink_map
    assert around(ours, far, frame_v2(0xABCDE, b"\x01\x02\x03\x04"), datagram=False) == [1, 2]
    assert ours.dropped["unknown_id"] == 1


def test_unknown_incompatibility_flags():
    ours, far = bound_codec()
    assert around(ours, far, frame_v2(0, b"\x00" * 9, crc_extra=50, flags=0x02), datagram=True) == [1, 2]
    assert ours.dropped["flags"] == 1


@pytest.mark.parametrize("datagram", [True, False], ids=["datagrams", "stream"])
def test_mavlink1_frame_mixed_in(datagram):
    ours, far = bound_codec()
    v1 = attitude(99).pack(PACKER, force_mavlink1=True)
    assert v1[0] == 0xFE
    assert around(ours, far, bytes(v1), datagram=datagram) == [1, 2]
    assert ours.dropped["mavlink1"] == 1


@pytest.mark.parametrize("datagram", [True, False], ids=["datagrams", "stream"])
def test_garbage_full_of_start_bytes(datagram):
    ours, far = bound_codec()
    rng = np.random.default_rng(1)
    garbage = rng.choice([0xFD, 0xFE, 0x00, 0xFF, 0x1C], size=2000).astype(np.uint8).tobytes()
    assert around(ours, far, garbage, datagram=datagram) == [1, 2]
    assert ours.garbage_bytes + sum(ours.dropped.values()) > 0


def test_a_frame_split_across_stream_chunks_is_reassembled():
    ours, far = bound_codec()
    data = b"".join(far.encode(attitude(k)) for k in range(50))
    got = []
    for k in range(0, len(data), 7):
        got += ours.feed(data[k : k + 7])
    assert times(got) == list(range(50))
    assert sum(ours.dropped.values()) == 0


def _flood(seed: int, n: int):
    """n packets, a quarter of them bad in assorted ways; returns (packets, times of the valid ones)."""
    far = vehicle_codec()
    rng = np.random.default_rng(seed)
    packets, valid = [], []
    for k in range(n):
        good = far.encode(attitude(k))
        kind = rng.integers(8)
        if kind == 0:
            packets.append(rng.integers(0, 256, rng.integers(1, 300)).astype(np.uint8).tobytes())
        elif kind == 1:
            bad = bytearray(good)
            bad[rng.integers(1, len(bad))] ^= 1 << int(rng.integers(8))
            packets.append(bytes(bad))
        elif kind == 2:
            packets.append(good[: rng.integers(1, len(good))])
        elif kind == 3 and k % 3 == 0:
            packets.append(bytes(attitude(k).pack(PACKER, force_mavlink1=True)))
        else:
            packets.append(good)
            valid.append(k)
    return packets, valid


def test_flood_of_ten_thousand_packets_as_datagrams():
    packets, valid = _flood(seed=7, n=10_000)
    ours, far = bound_codec()
    valid_set = set(valid)
    start = time.perf_counter()
    got, silent = [], []
    for k, packet in enumerate(packets):
        before = ours.garbage_bytes + sum(ours.dropped.values())
        decoded = ours.feed(packet, datagram=True)
        got += decoded
        if k not in valid_set and (decoded or ours.garbage_bytes + sum(ours.dropped.values()) == before):
            silent.append(k)
    elapsed = time.perf_counter() - start
    assert times(got) == valid
    assert silent == []  # every bad packet was dropped and counted
    assert elapsed < 10.0


def test_flood_as_one_stream_in_random_chunks():
    packets, valid = _flood(seed=11, n=10_000)
    ours, far = bound_codec()
    data = b"".join(packets)
    rng = np.random.default_rng(3)
    got, k = [], 0
    while k < len(data):
        step = int(rng.integers(1, 600))
        got += ours.feed(data[k : k + step])
        k += step
    got += ours.feed(b"\x00" * 300)  # the stream goes on: a last start byte in junk waits for its length
    assert times(got) == valid  # resyncing one byte after each failed frame loses no valid frame
    assert sum(ours.dropped.values()) > 0.2 * (len(packets) - len(valid))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.booleans())
def test_never_raises_and_keeps_decoding_afterwards(data, datagram):
    ours, far = bound_codec()
    ours.feed(data, datagram=datagram)
    if not datagram:
        ours.feed(b"\x00" * 300)  # flush any partial frame the junk left open on the stream
    assert times(ours.feed(far.encode(attitude(5)), datagram=datagram)) == [5]


# -- frames ---------------------------------------------------------------------------------------


def test_world_ned_to_enu():
    assert frames.ned_to_enu([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]
    assert frames.enu_to_ned(frames.ned_to_enu([1.0, -2.0, 0.5])).tolist() == [1.0, -2.0, 0.5]


@pytest.mark.parametrize(
    "ned, enu",
    [(0.0, math.pi / 2), (math.pi / 2, 0.0), (math.pi, -math.pi / 2), (-math.pi / 2, -math.pi),
     (math.pi / 4, math.pi / 4)],
    ids=["north", "east", "south", "west", "north-east"],
)
def test_yaw_ned_to_enu(ned, enu):
    assert frames.yaw_ned_to_enu(ned) == pytest.approx(enu)
    assert frames.wrap(frames.yaw_enu_to_ned(enu) - ned) == pytest.approx(0.0, abs=1e-12)


def test_body_frd_to_flu():
    assert frames.frd_to_flu([1.0, 2.0, 3.0]).tolist() == [1.0, -2.0, -3.0]
    assert frames.flu_to_frd([0.0, 0.0, 0.7]).tolist() == [0.0, -0.0, -0.7]  # yaw rate CCW -> negative about down


def test_quaternion_from_euler():
    assert frames.quaternion_from_euler(0.0, 0.0, 0.0) == pytest.approx([1.0, 0.0, 0.0, 0.0])
    half = math.sqrt(0.5)
    assert frames.quaternion_from_euler(0.0, 0.0, math.pi / 2) == pytest.approx([half, 0.0, 0.0, half])
    assert frames.quaternion_from_euler(0.0, -0.2, 0.0) == pytest.approx([math.cos(0.1), 0.0, -math.sin(0.1), 0.0])
    rng = np.random.default_rng(0)
    for roll, pitch, yaw in rng.uniform(-1.2, 1.2, (20, 3)):
        q = frames.quaternion_from_euler(roll, pitch, yaw)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        assert Quaternion(q).euler == pytest.approx([roll, pitch, yaw])  # pymavlink's independent inverse


def test_tilt_signs_and_limit():
    g = frames.GRAVITY
    roll, pitch = frames.tilt_from_acceleration(g * math.tan(0.1), 0.0, 0.5)
    assert (roll, pitch) == pytest.approx((0.0, -0.1))  # forward: nose down
    roll, pitch = frames.tilt_from_acceleration(0.0, g * math.tan(0.1), 0.5)
    assert (roll, pitch) == pytest.approx((-0.1, 0.0))  # left (ours): left side down, negative FRD roll
    assert frames.tilt_from_acceleration(-100.0, 100.0, 0.3) == pytest.approx((-0.3, 0.3))


def test_odometry_from_ned():
    # Facing east (NED yaw pi/2), flying north at 1 m/s, climbing 0.5 m/s: north is to the drone's left.
    odo = frames.odometry_from_ned([1.0, 2.0, -3.0], [1.0, 0.0, -0.5], math.pi / 2)
    assert odo.yaw == pytest.approx(0.0)
    assert odo.position == pytest.approx((2.0, 1.0, 3.0))
    assert odo.velocity_world == pytest.approx((0.0, 1.0, 0.5))
    assert (odo.vx, odo.vy) == pytest.approx((0.0, 1.0))
    # Facing north-west, flying north-west: straight ahead.
    odo = frames.odometry_from_ned([0.0, 0.0, 0.0], [math.sqrt(0.5), -math.sqrt(0.5), 0.0], -math.pi / 4)
    assert (odo.vx, odo.vy) == pytest.approx((1.0, 0.0))
    assert (odo.vx, odo.vy) == pytest.approx(tuple(world_to_yaw(odo.velocity_world[:2], odo.yaw)))


def test_velocity_target_ned():
    # Facing north (ENU yaw pi/2), hovering, asked to accelerate forward at 1 m/s^2 with tau 0.5, climb 0.3.
    target = frames.velocity_target_ned([0.0, 0.0, 0.0], [1.0, 0.0], math.pi / 2, 0.5, 0.3)
    assert target.tolist() == pytest.approx([0.5, 0.0, -0.3])
    # Facing east, moving east at 1 m/s, asked to accelerate left (north) at 2: v + a * tau.
    target = frames.velocity_target_ned([1.0, 0.0, 0.0], [0.0, 2.0], 0.0, 0.5, 0.0)
    assert target.tolist() == pytest.approx([1.0, 1.0, 0.0])


# -- vehicle time onto our clock ------------------------------------------------------------------


def test_time_mapping_is_the_lower_envelope():
    sync = VehicleTime(window=5.0)
    rng = np.random.default_rng(2)
    offset = 100.0  # our clock = vehicle clock + 100 s
    mapped = []
    for k in range(300):
        vehicle_ms = 1000 + 33 * k
        received = vehicle_ms / 1000.0 + offset + 0.002 + rng.exponential(0.01)
        mapped.append((sync.to_clock(vehicle_ms, received), vehicle_ms / 1000.0 + offset, received))
    late = mapped[50:]
    assert all(m <= r + 1e-12 for m, _, r in mapped)  # never after it arrived
    assert max(abs(m - (t + 0.002)) for m, t, _ in late) < 0.002  # within the fastest delivery's jitter


def test_time_mapping_restarts_when_the_vehicle_reboots():
    sync = VehicleTime()
    for k in range(10):
        sync.to_clock(50_000 + 100 * k, 10.0 + 0.1 * k + 0.5)  # 0.5 s of delay on every message
    assert sync.to_clock(51_000, 11.5) == pytest.approx(11.5)
    assert sync.to_clock(200, 12.0) == pytest.approx(12.0)  # booted again: time went back
    assert sync.reboots == 1
    assert sync.to_clock(300, 12.1) == pytest.approx(12.1)


def test_time_mapping_follows_drift_through_its_window():
    sync = VehicleTime(window=2.0)
    for k in range(4000):  # our clock runs 500 ppm fast (a crystal is off by 20-100 ppm)
        vehicle = 0.05 * k
        result = sync.to_clock(int(vehicle * 1000), 1.0005 * vehicle + 0.001)
    assert result == pytest.approx(1.0005 * vehicle + 0.001, abs=0.005)


def test_a_delay_that_grows_and_stays_is_not_taken_for_a_clock_offset():
    sync = VehicleTime(window=10.0)
    ages = []
    for k in range(3000):  # 30 Hz for 100 s; from 10 s on every message is 0.7 s late (a congested radio)
        vehicle = k / 30.0
        received = vehicle + 0.002 + (0.7 if vehicle >= 10.0 else 0.0)
        ages.append(received - sync.to_clock(int(vehicle * 1000), received))
    assert min(ages[300:]) > 0.6  # still 0.7 s old a minute and a half later: odometry stays stale
