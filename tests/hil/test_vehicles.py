"""The daemon (`follower run`) flies each simulated vehicle over its real protocol, in another process:
connection and console, an operator's take-off and engage with the shipped A1 policy on the vehicle's
RTSP camera, the dead-man when the daemon is killed, and a pilot's mode change.

What is asserted comes from the vehicle's side (what it actually received and did), read on its
truth side channel, not from the daemon's own account.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import time

import numpy as np
import pytest
import zmq

from tests.hil.conftest import FOLLOWER, PROTOCOLS, ROOT, wait_for

pytestmark = pytest.mark.slow

# After the daemon dies, how long each vehicle may take to hover on its own (its timeout, plus settling):
# ArduPilot levels after GUID_TIMEOUT (3 s); PX4 leaves OFFBOARD after COM_OF_LOSS_T (1 s) for a hold;
# the Bebop hovers about 0.25 s after its last PCMD.
HOVER_WITHIN = {"ardupilot": 4.5, "px4": 2.5, "bebop": 1.5}
# The mode a pilot's RC switch selects. (The Bebop has no modes and one controller at a time: us.)
PILOT = {"ardupilot": "LOITER", "px4": "POSCTL"}
REPORTS_SWITCH_WITHIN = {"ardupilot": 0.05, "px4": 1.05}  # s: ArduCopter sends a HEARTBEAT at once


def last_command_time(truth: dict, protocol: str) -> float | None:
    """World time of the last movement command the vehicle received from us."""
    return truth["bebop"]["last_pcmd_time"] if protocol == "bebop" else truth["setpoint_time"]


def link_status(daemon) -> dict | None:
    """The daemon's status once its link is connected and knows whether the vehicle is airborne."""
    status = daemon.status()
    link = status.get("link")
    return status if link and link["connection"] == "connected" and link["airborne"] is not None else None


def take_off_and_engage(vehicle, daemon) -> None:
    """The operator's sequence: take off, put the vehicle in our mode, engage."""
    wait_for(lambda: link_status(daemon), 20, "the link to connect")
    reply = daemon.vehicle("takeoff")
    assert reply["ok"], reply
    wait_for(lambda: vehicle.state()["position"][2] > 0.8, 30, "the vehicle to take off")
    wait_for(lambda: daemon.vehicle("guided")["ok"], 15, "the vehicle to take 'guided' (after its take-off)")
    wait_for(lambda: (daemon.status()["link"] or {}).get("accepts_commands"), 15, "the vehicle to accept commands")
    wait_for(lambda: daemon.request("engage")["ok"], 15, "engage to be accepted (frames arriving)")
    wait_for(lambda: daemon.status()["state"] == "engaged", 5, "the daemon to engage")


ENGAGED_SHARE = 0.9  # of the status samples in a flight; the rest may be holds that resume by themselves


def fly_engaged(vehicle, daemon, seconds: float) -> list[dict]:
    """Fly for `seconds` and return the vehicle's truth at 10 Hz. The daemon must say ENGAGED in at least
    ENGAGED_SHARE of the status samples taken beside them, and be ENGAGED at the end: a passing fault
    on a loaded machine (a late frame or inference) may hold it for a hold-off, but it resumes on its
    own (a fault that needs the operator, such as the fence's margin, fails here), and the failure
    names what held it."""
    truths, states = [], []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        truths.append(vehicle.state())
        status = daemon.status()
        states.append((status["state"], status["reason"]))
        time.sleep(0.1)
    holds = sorted({reason for state, reason in states if state != "engaged"})
    engaged = sum(state == "engaged" for state, _ in states) / len(states)
    assert engaged >= ENGAGED_SHARE, f"engaged in {engaged:.0%} of the flight; held for: {holds}"
    wait_for(lambda: daemon.status()["state"] == "engaged", 2.0,
             f"the daemon to be engaged again at the end (held for: {holds})")
    return truths


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_the_console_shows_link_health_mode_and_armed(hil, protocol):
    vehicle = hil.vehicle(protocol)
    daemon = hil.daemon(vehicle)
    status = wait_for(lambda: link_status(daemon), 20, "the link to connect")
    link = status["link"]
    assert link["mode"] and link["armed"] is False and link["airborne"] is False
    assert link["accepts_commands"] is False and link["reason"]
    assert status["state"] == "passive" and "vehicle_refuses" in status["faults"]
    if protocol == "bebop":  # the daemon asked for its video on the port it reads, as a real Bebop needs
        bebop = vehicle.state()["bebop"]
        assert bebop["requested_stream_port"] == bebop["stream_port"] == vehicle.link_section["stream_port"]
        assert bebop["stream_port_mismatches"] == 0
    reply = daemon.request("engage")
    assert not reply["ok"] and link["reason"].split(":")[0] in reply["message"]
    # The same through the operator's command line.
    out = subprocess.run(FOLLOWER + ["console", "status", "--json", "--endpoint", daemon.console.endpoint],
                         cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and '"connection": "connected"' in out.stdout and '"armed": false' in out.stdout
    # The operator's take-off, from the command line too: the vehicle climbs.
    out = subprocess.run(FOLLOWER + ["console", "takeoff", "--endpoint", daemon.console.endpoint],
                         cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    wait_for(lambda: vehicle.state()["position"][2] > 0.5, 30, "the vehicle to take off")
    assert daemon.status()["state"] == "passive"  # taking off is the vehicle's doing, not a flight of ours


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_a2_flies_the_vehicle_and_the_dead_man_hovers_it_when_the_daemon_is_killed(hil, protocol):
    # A still user and A2, the shipped vehicle configs' policy: this is about the protocol path and the
    # dead-man. Station keeping with a moving user is measured by the closed-loop experiments and
    # bench/soak.py; A1 is not flown here because a head that drifts out of its view to the right is
    # looked for on the left (docs/learning.md, known limitations; it failed this test on the Bebop in CI once).
    vehicle = hil.vehicle(protocol, user="still")
    daemon = hil.daemon(vehicle, policy="a2")
    take_off_and_engage(vehicle, daemon)

    # Fly: the user stands 1.5 m ahead; A2 must keep them in view and near the target distance.
    truths = fly_engaged(vehicle, daemon, 12.0)
    errors = np.array([(t["errors"]["distance"], t["errors"]["azimuth"]) for t in truths])
    assert np.median(errors[:, 0]) < 0.6, f"median distance error {np.median(errors[:, 0]):.2f} m"
    assert np.percentile(errors[:, 1], 90) < math.radians(35), "the user left the middle of the view"
    before = vehicle.state()
    assert before["t"] - last_command_time(before, protocol) < 0.2  # commands were streaming

    # kill -9: no goodbye, no last hover from the daemon.
    daemon.process.signal(signal.SIGKILL)
    killed = before["t"]

    def hovering():
        s = vehicle.state()
        tilt = max(abs(v) for v in s["tilt"])
        hover = tilt < math.radians(1.5) and abs(s["velocity"][2]) < 0.1 and abs(s["wz"]) < 0.05
        return s if hover else None
    if protocol == "px4":  # COM_OF_LOSS_T (1 s): its own failsafe takes over
        wait_for(lambda: vehicle.state()["mode"] != "OFFBOARD", 2.0, "PX4 to leave OFFBOARD")
    s = wait_for(hovering, HOVER_WITHIN[protocol] + 2.0, "the vehicle to hover on its own")
    assert s["t"] - killed < HOVER_WITHIN[protocol], f"hovering only {s['t'] - killed:.1f} s after the kill"
    assert s["position"][2] > 0.5 and not s["on_ground"]


@pytest.mark.parametrize("protocol", sorted(PILOT))
def test_a_pilots_mode_change_stops_our_commands_at_once(hil, protocol):
    vehicle = hil.vehicle(protocol)
    daemon = hil.daemon(vehicle, policy="a1")
    take_off_and_engage(vehicle, daemon)
    time.sleep(1.0)

    reply = vehicle.truth.pilot(PILOT[protocol])
    assert reply["ok"], reply
    switched = vehicle.state()["t"]
    status = wait_for(lambda: (s := daemon.status())["state"] == "passive" and s, 2.0, "the daemon to go passive")
    assert "vehicle stopped accepting commands" in status["reason"]
    time.sleep(1.0)
    truth = vehicle.state()
    # The daemon learns of the switch from the vehicle (ArduCopter sends a HEARTBEAT at once; PX4 waits
    # for its next 1 Hz HEARTBEAT), and from then on sends nothing.
    assert last_command_time(truth, protocol) - switched < REPORTS_SWITCH_WITHIN[protocol] + 0.05
    assert truth["mode"] == PILOT[protocol]  # and the daemon never asked for its mode back


def garbage(count: int, seed: int = 0) -> list[bytes]:
    """Malformed datagrams of every kind the codecs drop: random bytes, MAVLink 2 and ARNetworkAL headers
    with lying lengths, truncated frames."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        body = rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        kind = i % 4
        if kind == 1:
            body = b"\xfd" + bytes([255, 0, 0, 0, 1, 1]) + body  # MAVLink 2 magic, length 255, short body
        elif kind == 2:
            body = bytes([4, 127, i % 256]) + (60000).to_bytes(4, "little") + body  # ARNetworkAL, size 60000
        elif kind == 3:
            body = body[:3]
        out.append(body)
    return out


@pytest.mark.parametrize("protocol", ["ardupilot", "bebop"])
def test_a_flood_of_malformed_packets_at_the_daemon_leaves_the_tick_and_the_flight_alone(hil, protocol):
    vehicle = hil.vehicle(protocol, daemon_listens=True)
    daemon = hil.daemon(vehicle, policy="a1")
    take_off_and_engage(vehicle, daemon)
    port = vehicle.link_section["d2c_port"] if protocol == "bebop" else int(vehicle.link_section["address"].split(":")[2])
    packets = garbage(10_000)
    before, t0 = daemon.status(), time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for i, packet in enumerate(packets):  # in bursts of 200, so that the kernel's buffer takes most
            sock.sendto(packet, ("127.0.0.1", port))
            if i % 200 == 199:
                time.sleep(0.01)
    time.sleep(2.0)
    after, t1 = daemon.status(), time.monotonic()
    rate = (after["ticks"] - before["ticks"]) / (t1 - t0)
    assert rate > 27.0, f"the tick ran at {rate:.1f} Hz during the flood"
    assert after["deadline_misses"] - before["deadline_misses"] <= 3
    assert after["state"] == "engaged" and after["link"]["connection"] == "connected"
    if protocol == "bebop":  # from another port than the drone's: refused before decoding
        dropped, counted = after["link"]["foreign_datagrams"], after["link"]
        assert dropped >= 500, f"the link counted too little dropped: {counted}"
    else:  # not from the vehicle's address: dropped unread, before the codec
        transport = after["link"]["transport"]
        assert transport["spoofed"] >= 500, f"the link counted too little spoofed: {transport}"


def console_garbage(count: int, seed: int = 1) -> list[bytes]:
    """Requests a hostile or broken console client sends: random bytes, invalid UTF-8, bracket bombs,
    JSON of the wrong shape, every command with absurd arguments."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        kind = i % 6
        if kind == 0:
            out.append(rng.integers(0, 256, int(rng.integers(1, 2000)), dtype=np.uint8).tobytes())
        elif kind == 1:
            out.append(b"[" * int(rng.integers(100, 4000)))
        elif kind == 2:
            out.append(b'{"cmd": "\xff\xfe' + bytes([0xC3, 0x28, 0xED, 0xA0, 0x80]) + b'"}')
        elif kind == 3:
            out.append(json.dumps([1, {"cmd": None}, "engage"]).encode())
        elif kind == 4:
            cmd = ["set", "use", "vehicle", "engage", "land", "release", "status"][i % 7]
            out.append(json.dumps({"cmd": cmd, "key": "fence.x", "value": [1e308, -1e308], "policy": "../../etc",
                                   "action": "arm" * 50}).encode())
        else:
            out.append(json.dumps({"cmd": "set", "key": "controller.distance", "value": "NaN"}).encode())
    return out


def test_a_console_flood_of_garbage_leaves_the_commands_streaming(hil):
    """Asserted on the vehicle: movement commands keep arriving at 30 Hz while hostile clients flood the
    console, and the daemon still engaged and answering afterwards."""
    vehicle = hil.vehicle("ardupilot")
    daemon = hil.daemon(vehicle, policy="a1")
    take_off_and_engage(vehicle, daemon)
    endpoint = daemon.console.endpoint
    context = zmq.Context()
    requests = console_garbage(1200)
    t0 = time.monotonic()
    sent = answered = 0
    try:
        sockets = []
        for _ in range(8):
            sock = context.socket(zmq.REQ)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.RCVTIMEO, 2000)
            sock.connect(endpoint)
            sockets.append(sock)
        for batch in np.array_split(np.arange(1200), 150):
            for sock, k in zip(sockets, batch):
                sock.send(requests[int(k)])
                sent += 1
            for sock, _ in zip(sockets, batch):
                reply = json.loads(sock.recv())  # every request gets a JSON answer
                assert reply["ok"] in (True, False)
                answered += 1
        for sock in sockets:
            sock.close()
    finally:
        context.term()
    t1 = time.monotonic()
    received = [t for t, _, _ in vehicle.truth.commands() if t0 <= t <= t1]
    gaps = np.diff(received)
    assert answered == sent and t1 - t0 > 1.0
    assert len(received) >= 27 * (t1 - t0), f"{len(received)} commands in {t1 - t0:.1f} s of flood"
    assert gaps.max() < 0.2, f"the vehicle went {gaps.max():.3f} s without a command during the flood"
    status = daemon.status()
    assert status["state"] == "engaged", status["reason"]
