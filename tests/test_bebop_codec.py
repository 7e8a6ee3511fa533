"""The ARSDK3 codec, sans-IO: frames, ARCommands, acknowledgements, retries, duplicates, pings, and
every kind of malformed input (dropped and counted, never raised). Times are plain numbers."""

import random
import struct
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from follower.links.bebop.codec import (
    ACK_RETRIES,
    ACK_TIMEOUT,
    EMERGENCY_TIMEOUT,
    MAX_DATAGRAM,
    Acknowledged,
    ArNetwork,
    CommandReceived,
    DecodeError,
    Frame,
    FrameType,
    PongReceived,
    SendFailed,
    UnknownCommandReceived,
    decode_args,
    decode_command,
    encode_args,
    encode_command,
    parse_datagram,
)
from follower.links.bebop.commands import BY_NAME, COMMANDS

ROOT = Path(__file__).resolve().parents[1]
XML_DIR = ROOT / ".peers/pyparrot/lib/python3.11/site-packages/pyparrot/commandsandsensors"


def frames_of(datagrams):
    out = []
    for d in datagrams:
        frames, problems = parse_datagram(d)
        assert problems == []
        out += frames
    return out


def command_frame(name, seq, buffer, kind=FrameType.DATA_WITH_ACK, **args):
    return Frame(kind, buffer, seq, encode_command(name, **args)).encode()


# -- the table against Parrot's XML ---------------------------------------------------------------


def _xml_commands():
    table = {}
    for path in sorted(XML_DIR.glob("*.xml")):
        project = ET.parse(path).getroot()
        if project.tag != "project":
            continue
        for klass in project:
            if klass.tag not in ("myclass", "class"):
                continue
            for cmd in klass.findall("cmd"):
                name = f"{project.get('name')}.{klass.get('name')}.{cmd.get('name')}"
                table[name] = {
                    "ids": (int(project.get("id")), int(klass.get("id")), int(cmd.get("id"))),
                    "args": tuple((a.get("name"), a.get("type")) for a in cmd.findall("arg")),
                    "buffer": cmd.get("buffer", "ACK"),
                    "retry_forever": cmd.get("timeout") == "RETRY",
                    "enums": {a.get("name"): tuple(e.get("name") for e in a.findall("enum"))
                              for a in cmd.findall("arg") if a.get("type") == "enum"},
                }
    return table


@pytest.mark.skipif(not XML_DIR.is_dir(), reason=f"pyparrot peer venv missing ({XML_DIR}); run scripts/peers.sh")
def test_command_table_matches_parrots_xml():
    xml = _xml_commands()
    assert len(xml) > 300  # the XML really was read
    for spec in COMMANDS:
        assert spec.name in xml, spec.name
        entry = xml[spec.name]
        assert spec.ids == entry["ids"], spec.name
        assert spec.args == entry["args"], spec.name
        assert spec.buffer == entry["buffer"], spec.name
        assert spec.retry_forever == entry["retry_forever"], spec.name
        assert spec.enums == entry["enums"], spec.name


# -- frames and commands ---------------------------------------------------------------------------


def test_frame_layout_and_several_frames_per_datagram():
    a = Frame(FrameType.DATA, 10, 7, b"abc").encode()
    assert a == bytes([2, 10, 7]) + struct.pack("<I", 10) + b"abc"
    b = Frame(FrameType.ACK, 139, 255, b"\x05").encode()
    frames, problems = parse_datagram(a + b + Frame(FrameType.DATA_WITH_ACK, 126, 0).encode())
    assert problems == []
    assert frames == [Frame(2, 10, 7, b"abc"), Frame(1, 139, 255, b"\x05"), Frame(4, 126, 0, b"")]


def test_pcmd_bytes_are_what_a_real_client_sends():
    # pyparrot's send_single_pcmd_command packs "<BBBIBBHBbbbbI" with size 20: the same bytes.
    payload = encode_command("ardrone3.Piloting.PCMD", flag=1, roll=-20, pitch=50, yaw=-100, gaz=7,
                             timestampAndSeqNum=0x03000010)
    frame = Frame(FrameType.DATA, 10, 9, payload).encode()
    assert frame == struct.pack("<BBBIBBHBbbbbI", 2, 10, 9, 20, 1, 0, 2, 1, -20, 50, -100, 7, 0x03000010)
    decoded = decode_command(payload)
    assert decoded.name == "ardrone3.Piloting.PCMD"
    assert decoded.args == {"flag": 1, "roll": -20, "pitch": 50, "yaw": -100, "gaz": 7, "timestampAndSeqNum": 0x03000010}


def test_every_argument_type_round_trips():
    layout = tuple((f"a_{t}", t) for t in ("u8", "i8", "u16", "i16", "u32", "i32", "u64", "i64", "float", "double",
                                           "string", "enum"))
    values = {"a_u8": 255, "a_i8": -128, "a_u16": 65535, "a_i16": -32768, "a_u32": 2**32 - 1, "a_i32": -2**31,
              "a_u64": 2**64 - 1, "a_i64": -2**63, "a_float": 1.5, "a_double": -1e300, "a_string": "café ✓",
              "a_enum": 7}
    data = encode_args(layout, values)
    assert len(data) == 1 + 1 + 2 + 2 + 4 + 4 + 8 + 8 + 4 + 8 + len("café ✓".encode()) + 1 + 4
    assert decode_args(layout, data) == values
    # An enum is 4 bytes on the wire (pyparrot reads one: right only as the last argument, little-endian).
    assert encode_args((("e", "enum"),), {"e": 3}) == b"\x03\x00\x00\x00"


def test_enum_names_and_flying_state():
    c = decode_command(encode_command("ardrone3.PilotingState.FlyingStateChanged", state=2))
    assert c.label("state") == "hovering"
    assert decode_command(encode_command("ardrone3.PilotingState.FlyingStateChanged", state=42)).label("state") == "unknown(42)"


def test_encoding_refuses_bad_arguments_with_a_clear_error():
    with pytest.raises(ValueError, match="roll"):
        encode_command("ardrone3.Piloting.PCMD", flag=1, roll=300, pitch=0, yaw=0, gaz=0, timestampAndSeqNum=0)
    with pytest.raises(ValueError, match="missing or unknown"):
        encode_command("ardrone3.Piloting.PCMD", flag=1)


@pytest.mark.parametrize(
    "payload, message",
    [
        (b"\x01\x00", "shorter than its 4-byte header"),
        (encode_command("ardrone3.Piloting.PCMD", flag=1, roll=0, pitch=0, yaw=0, gaz=0, timestampAndSeqNum=0)[:-1],
         "truncated"),
        (encode_command("ardrone3.Piloting.TakeOff") + b"\x00", "1 bytes after the last argument"),
        (encode_command("ardrone3.PilotingState.AltitudeChanged", altitude=1.0)[:8], "truncated"),
    ],
)
def test_malformed_commands_raise_decode_error(payload, message):
    with pytest.raises(DecodeError, match=message):
        decode_command(payload)


def test_string_argument_errors():
    with pytest.raises(DecodeError, match="NUL"):
        decode_args((("s", "string"),), b"abc")
    with pytest.raises(DecodeError, match="UTF-8"):
        decode_args((("s", "string"),), b"\xff\xfe\x00")


def test_unknown_command_ids_are_not_errors():
    assert decode_command(struct.pack("<BBH", 1, 99, 7)) == (1, 99, 7)


# -- malformed datagrams into the state machine ------------------------------------------------------


@pytest.mark.parametrize(
    "datagram, counter",
    [
        (b"\x02\x7f", "malformed_frames"),  # truncated header
        (struct.pack("<BBBI", 2, 127, 0, 3), "malformed_frames"),  # size smaller than the header
        (struct.pack("<BBBI", 2, 127, 0, 500) + b"x" * 10, "malformed_frames"),  # size beyond the datagram
        (struct.pack("<BBBI", 9, 127, 0, 7), "malformed_frames"),  # unknown frame type
        (Frame(2, 127, 0, b"\x01").encode(), "malformed_commands"),  # payload shorter than a command header
        (Frame(1, 139, 0, b"\x01\x02").encode(), "malformed_commands"),  # ack of two bytes
        (Frame(2, 1, 0, b"\x00" * 5).encode(), "malformed_commands"),  # pong that is not our timestamp
        (Frame(2, 127, 0, struct.pack("<BBH", 1, 99, 7)).encode(), "unknown_commands"),
        (Frame(2, 42, 0, encode_command("ardrone3.Piloting.TakeOff")).encode(), "unexpected_buffer"),
        (Frame(1, 139, 3, b"\x03").encode(), "unexpected_acks"),  # ack for nothing we sent
    ],
)
def test_malformed_input_is_dropped_and_counted(datagram, counter):
    net = ArNetwork("controller")
    assert [e for e in net.feed(datagram, 0.0) if isinstance(e, CommandReceived)] == []  # an unknown one is reported
    assert net.counters[counter] == 1
    # The machine still works afterwards.
    events = net.feed(command_frame("ardrone3.PilotingState.AltitudeChanged", 1, 127, FrameType.DATA, altitude=2.5), 0.0)
    assert [e.command.args for e in events] == [{"altitude": 2.5}]


def test_good_frames_before_a_bad_size_are_kept():
    net = ArNetwork("controller")
    good = command_frame("ardrone3.PilotingState.AltitudeChanged", 1, 127, FrameType.DATA, altitude=1.0)
    events = net.feed(good + struct.pack("<BBBI", 2, 127, 2, 9999), 0.0)
    assert len(events) == 1 and net.counters["malformed_frames"] == 1


def test_a_flood_of_garbage_never_raises_and_is_counted():
    rng = random.Random(7)
    net = ArNetwork("controller")
    for _ in range(10_000):
        net.feed(bytes(rng.randrange(256) for _ in range(rng.randrange(0, 64))), 0.0)
    dropped = sum(net.counters[k] for k in ("malformed_frames", "malformed_commands", "unknown_commands",
                                            "unexpected_buffer", "unexpected_acks", "duplicates"))
    assert dropped >= 9_000
    assert net.counters["commands_received"] <= 10  # random bytes almost never make a valid command
    events = net.feed(command_frame("ardrone3.PilotingState.AltitudeChanged", 200, 127, FrameType.DATA, altitude=3.0), 1.0)
    assert events and events[-1].command.args == {"altitude": 3.0}


def test_mutated_valid_frames_never_raise():
    rng = random.Random(11)
    valid = [command_frame("ardrone3.PilotingState.FlyingStateChanged", 1, 126, state=2),
             command_frame("ardrone3.PilotingState.SpeedChanged", 2, 127, FrameType.DATA, speedX=1.0, speedY=2.0, speedZ=0.0),
             Frame(FrameType.ACK, 139, 0, b"\x00").encode(), Frame(FrameType.DATA, 0, 0, b"\x00" * 8).encode()]
    for role in ("controller", "device"):
        net = ArNetwork(role)
        for i in range(5_000):
            data = bytearray(rng.choice(valid) + rng.choice(valid))
            for _ in range(rng.randrange(1, 4)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            net.feed(bytes(data[: rng.randrange(len(data) + 1)]), float(i))
            net.handle_timer(float(i))
        assert sum(net.counters.values()) > 5_000


# -- acknowledgements and duplicates -----------------------------------------------------------------


def test_drone_events_are_acked_on_buffer_plus_128_and_duplicates_suppressed():
    net = ArNetwork("controller")
    event = command_frame("ardrone3.PilotingState.FlyingStateChanged", 5, 126, state=2)
    assert [e.command.label("state") for e in net.feed(event, 0.0)] == ["hovering"]
    assert frames_of(net.datagrams_to_send()) == [Frame(FrameType.ACK, 254, 0, b"\x05")]
    # The drone missed our ack and resends the same frame: acked again, not delivered twice.
    assert net.feed(event, 0.5) == []
    assert frames_of(net.datagrams_to_send()) == [Frame(FrameType.ACK, 254, 1, b"\x05")]
    assert net.counters["duplicates"] == 1
    # An old frame within the window is a duplicate; the next seq is new.
    assert net.feed(command_frame("ardrone3.PilotingState.FlyingStateChanged", 1, 126, state=3), 0.6) == []
    assert len(net.feed(command_frame("ardrone3.PilotingState.FlyingStateChanged", 6, 126, state=3), 0.7)) == 1
    # Far behind means the drone restarted its counter: accepted.
    assert len(net.feed(command_frame("ardrone3.PilotingState.FlyingStateChanged", 200, 126, state=0), 0.8)) == 1
    # Wrap-around: 255 -> 0 is new.
    net.feed(command_frame("ardrone3.PilotingState.FlyingStateChanged", 255, 126, state=1), 0.9)
    assert len(net.feed(command_frame("ardrone3.PilotingState.FlyingStateChanged", 0, 126, state=2), 1.0)) == 1


def test_non_ack_data_is_not_acked_but_old_frames_are_dropped():
    net = ArNetwork("controller")
    speed = lambda seq: command_frame("ardrone3.PilotingState.SpeedChanged", seq, 127, FrameType.DATA,
                                      speedX=1.0, speedY=0.0, speedZ=0.0)
    assert len(net.feed(speed(10), 0.0)) == 1
    assert net.datagrams_to_send() == []
    assert net.feed(speed(9), 0.0) == [] and net.counters["duplicates"] == 1


def test_sequence_numbers_are_per_buffer_and_wrap():
    net = ArNetwork("controller")
    for _ in range(300):
        net.send("ardrone3.Piloting.PCMD", 0.0, flag=0, roll=0, pitch=0, yaw=0, gaz=0, timestampAndSeqNum=0)
    net.send("ardrone3.Piloting.TakeOff", 0.0)
    frames = frames_of(net.datagrams_to_send())
    pcmd = [f.seq for f in frames if f.buffer == 10]
    assert pcmd[:3] == [0, 1, 2] and pcmd[255:258] == [255, 0, 1] and len(pcmd) == 300
    assert [(f.buffer, f.seq, f.type) for f in frames if f.buffer != 10] == [(11, 0, FrameType.DATA_WITH_ACK)]
    assert all(f.type == FrameType.DATA for f in frames if f.buffer == 10)


def test_frames_are_coalesced_into_datagrams_below_the_mtu():
    net = ArNetwork("controller")
    for _ in range(100):
        net.send("ardrone3.Piloting.PCMD", 0.0, flag=0, roll=0, pitch=0, yaw=0, gaz=0, timestampAndSeqNum=0)
    datagrams = net.datagrams_to_send()
    assert len(datagrams) == 2 and all(len(d) <= MAX_DATAGRAM for d in datagrams)
    assert len(frames_of(datagrams)) == 100


# -- retries -----------------------------------------------------------------------------------------


def test_acked_commands_are_retried_until_acked_then_the_next_one_goes():
    net = ArNetwork("controller")
    net.send("ardrone3.Piloting.TakeOff", 10.0)
    net.send("ardrone3.Piloting.Landing", 10.0)  # waits: one command in flight per acknowledged buffer
    (first,) = frames_of(net.datagrams_to_send())
    assert (first.buffer, first.seq) == (11, 0) and net.waiting == 2
    assert net.next_timer() == pytest.approx(10.0 + ACK_TIMEOUT)
    assert net.handle_timer(10.0 + ACK_TIMEOUT - 0.01) == [] and net.datagrams_to_send() == []
    net.handle_timer(10.0 + ACK_TIMEOUT)
    (again,) = frames_of(net.datagrams_to_send())
    assert again == first  # the same sequence number: the drone can tell it is a retry
    assert net.counters["retries"] == 1
    # An ack for another seq changes nothing; the right one completes it and releases Landing.
    assert net.feed(Frame(FrameType.ACK, 139, 0, b"\x07").encode(), 10.6) == []
    events = net.feed(Frame(FrameType.ACK, 139, 1, b"\x00").encode(), 10.6)
    assert events == [Acknowledged("ardrone3.Piloting.TakeOff", 2)]
    (landing,) = frames_of(net.datagrams_to_send())
    assert decode_command(landing.payload).name == "ardrone3.Piloting.Landing" and landing.seq == 1


def test_an_unacknowledged_command_is_given_up_after_its_retries():
    net = ArNetwork("controller")
    net.send("ardrone3.Piloting.Landing", 0.0)
    events, t = [], 0.0
    for _ in range(20):
        t += ACK_TIMEOUT
        events += net.handle_timer(t)
    assert events == [SendFailed("ardrone3.Piloting.Landing", 1 + ACK_RETRIES)]
    assert len(frames_of(net.datagrams_to_send())) == 1 + ACK_RETRIES
    assert net.waiting == 0 and net.next_timer() is None and net.counters["send_failed"] == 1


def test_emergency_and_retry_forever_commands_never_give_up():
    net = ArNetwork("controller")
    net.send("ardrone3.Piloting.Emergency", 0.0)
    net.send("common.Settings.AllSettings", 0.0)
    assert net.next_timer() == pytest.approx(EMERGENCY_TIMEOUT)
    for i in range(1, 201):
        net.handle_timer(i * ACK_TIMEOUT)
    frames = frames_of(net.datagrams_to_send())
    assert sum(f.buffer == 12 for f in frames) == 201 and sum(f.buffer == 11 for f in frames) == 201
    assert net.counters["send_failed"] == 0


def test_the_device_sends_events_on_its_own_buffers():
    drone = ArNetwork("device")
    drone.send("ardrone3.PilotingState.FlyingStateChanged", 0.0, state=1)
    drone.send("ardrone3.PilotingState.AltitudeChanged", 0.0, altitude=0.5)
    frames = frames_of(drone.datagrams_to_send())
    assert [(f.type, f.buffer) for f in frames] == [(FrameType.DATA_WITH_ACK, 126), (FrameType.DATA, 127)]
    # The controller acks; the drone's retry machine is satisfied.
    controller = ArNetwork("controller")
    controller.feed(b"".join(f.encode() for f in frames), 0.0)
    assert drone.feed(b"".join(controller.datagrams_to_send()), 0.01) == [Acknowledged("ardrone3.PilotingState.FlyingStateChanged", 1)]
    assert drone.waiting == 0


# -- ping ----------------------------------------------------------------------------------------------


def test_ping_is_echoed_as_pong_and_gives_the_round_trip_time():
    drone, controller = ArNetwork("device"), ArNetwork("controller")
    drone.ping(100.0)
    (ping,) = drone.datagrams_to_send()
    assert controller.feed(ping, 5.0) == []
    (pong,) = frames_of(controller.datagrams_to_send())
    assert pong.buffer == 1 and pong.type == FrameType.DATA and pong.payload == parse_datagram(ping)[0][0].payload
    (event,) = drone.feed(pong.encode(), 100.25)
    assert isinstance(event, PongReceived) and event.rtt == pytest.approx(0.25)
    # A 32-bit drone's 8-byte ping is echoed as it is.
    controller.feed(Frame(FrameType.DATA, 0, 3, b"12345678").encode(), 6.0)
    assert frames_of(controller.datagrams_to_send())[0].payload == b"12345678"


def test_command_received_carries_the_buffer():
    drone = ArNetwork("device")
    (event,) = drone.feed(command_frame("ardrone3.Piloting.TakeOff", 1, 11), 0.0)
    assert isinstance(event, CommandReceived) and event.buffer == 11 and event.command.args == {}
    assert BY_NAME["ardrone3.Piloting.TakeOff"] is event.command.spec


def test_unknown_commands_are_acknowledged_and_reported_by_their_ids():
    net = ArNetwork("controller")
    events = net.feed(Frame(FrameType.DATA_WITH_ACK, 126, 4, struct.pack("<BBHh", 0, 5, 7, -60)).encode(), 0.0)
    assert events == [UnknownCommandReceived((0, 5, 7), 126)]
    assert frames_of(net.datagrams_to_send()) == [Frame(FrameType.ACK, 254, 0, b"\x04")]
    assert net.counters["unknown_commands"] == 1


def test_alert_state_names_its_alerts():
    c = decode_command(encode_command("ardrone3.PilotingState.AlertStateChanged", state=3))
    assert c.label("state") == "critical_battery" and BY_NAME[c.name].buffer == "ACK"


def test_both_drone_to_controller_buffers_carry_any_kind_of_frame():
    """126 (events) and 127 (navdata) as the drone numbers them; an independent fake Bebop sent acknowledged
    events on 127 and plain data on 126, and both must still be read (and acked where asked)."""
    net = ArNetwork("controller")
    acked_navdata = command_frame("ardrone3.PilotingState.FlyingStateChanged", 9, 127, state=2)
    plain_event = command_frame("ardrone3.PilotingState.AltitudeChanged", 3, 126, FrameType.DATA, altitude=1.5)
    events = net.feed(acked_navdata + plain_event, 0.0)
    assert [(e.command.name.rsplit(".", 1)[1], e.buffer) for e in events] == [("FlyingStateChanged", 127),
                                                                               ("AltitudeChanged", 126)]
    assert frames_of(net.datagrams_to_send()) == [Frame(FrameType.ACK, 255, 0, b"\x09")]
