"""The simulated Bebop 2 in its own process, over real loopback sockets: a minimal controller built on
the codec drives it and the truth side channel checks what it did; then the independent client
pyparrot connects, reads its sensors and flies it."""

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

from follower.links.bebop.codec import ArNetwork, CommandReceived
from follower.links.bebop.discovery import HandshakeRequest, parse_response
from follower.sim.vehicles.world import TruthClient
from tests.sockets import free_port

ROOT = Path(__file__).resolve().parents[1]
PYPARROT = ROOT / ".peers/pyparrot/bin/python"




def wait_until(predicate, timeout: float, step: float = 0.05, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"{what} not reached within {timeout:g} s")


class SimProcess:
    """`follower sim vehicle --protocol bebop` in its own process, on free loopback ports (or the given
    discovery port, to play a drone that comes back)."""

    def __init__(self, discovery_port: int | None = None):
        self.discovery_port = discovery_port or free_port()
        self.truth_endpoint = f"tcp://127.0.0.1:{free_port()}"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "follower.cli", "sim", "vehicle", "--protocol", "bebop", "--seed", "1",
             "--listen", f"127.0.0.1:{self.discovery_port}", "--truth", self.truth_endpoint],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        )
        ready, _, _ = select.select([self.proc.stdout], [], [], 20.0)
        line = self.proc.stdout.readline() if ready else ""
        if line.strip() != "ready":
            self.proc.kill()
            raise AssertionError(f"simulated Bebop did not start: {line!r} {self.proc.stderr.read()[-2000:]}")
        self.client = TruthClient(self.truth_endpoint)

    def truth(self) -> dict:
        return self.client.truth()

    def bebop(self) -> dict:
        return self.truth()["bebop"]

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise


@pytest.fixture(scope="module")
def sim():
    process = SimProcess()
    yield process
    assert process.stop() == 0  # SIGTERM is a clean exit


class Controller:
    """A minimal ARSDK3 controller on the codec, with blocking sockets and timeouts."""

    def __init__(self, discovery_port: int):
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        with socket.create_connection(("127.0.0.1", discovery_port), timeout=2.0) as tcp:
            tcp.sendall(HandshakeRequest(d2c_port=self.udp.getsockname()[1], controller_name="test").encode())
            data = b""
            while not data.endswith(b"\0"):
                chunk = tcp.recv(4096)
                assert chunk, "the drone closed the handshake without answering"
                data += chunk
        self.answer = parse_response(data)
        self.drone = ("127.0.0.1", self.answer.c2d_port)
        self.net = ArNetwork("controller")
        self.received: list = []  # (time, Command)

    def send(self, name: str, **args) -> None:
        self.net.send(name, time.monotonic(), **args)
        self.flush()

    def pcmd(self, flag=1, roll=0, pitch=0, yaw=0, gaz=0) -> None:
        self.send("ardrone3.Piloting.PCMD", flag=flag, roll=roll, pitch=pitch, yaw=yaw, gaz=gaz, timestampAndSeqNum=0)

    def flush(self) -> None:
        for datagram in self.net.datagrams_to_send():
            self.udp.sendto(datagram, self.drone)

    def pump(self, duration: float, pcmd: dict | None = None) -> None:
        """Receive (and ack) for `duration` seconds, sending `pcmd` every 50 ms if given."""
        end = time.monotonic() + duration
        next_pcmd = time.monotonic()
        while (now := time.monotonic()) < end:
            if pcmd is not None and now >= next_pcmd:
                self.pcmd(**pcmd)
                next_pcmd = now + 0.05
            ready, _, _ = select.select([self.udp], [], [], min(0.02, max(0.0, end - now)))
            if ready:
                data = self.udp.recv(65535)
                for event in self.net.feed(data, time.monotonic()):
                    if isinstance(event, CommandReceived):
                        self.received.append((time.monotonic(), event.command))
            self.net.handle_timer(time.monotonic())
            self.flush()

    def named(self, name: str) -> list:
        return [c for _, c in self.received if c.name.endswith(name)]

    def states(self) -> list[str]:
        return [c.label("state") for c in self.named(".FlyingStateChanged")]

    def pump_until(self, predicate, timeout: float, what: str, pcmd: dict | None = None):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.pump(0.05, pcmd)
            if predicate():
                return
        raise AssertionError(f"{what} not seen within {timeout:g} s; flying states {self.states()}")

    def close(self) -> None:
        self.udp.close()


@pytest.fixture
def controller(sim):
    c = Controller(sim.discovery_port)
    yield c
    c.close()
    sim.client.pilot("land")  # the next test starts on the floor, whatever this one left
    wait_until(lambda: sim.bebop()["flying_state"] in ("landed", "emergency"), 10.0, what="landed after the test")


def take_off(controller, sim) -> float:
    """Take off from landed; returns how long until it reported hovering."""
    wait_until(lambda: sim.bebop()["flying_state"] == "landed", 10.0, what="landed before take-off")
    t0 = time.monotonic()
    controller.send("ardrone3.Piloting.TakeOff")
    controller.pump_until(lambda: "hovering" in controller.states(), 6.0, "hovering after take-off")
    return time.monotonic() - t0


def land(controller, sim) -> None:
    controller.send("ardrone3.Piloting.Landing")
    controller.pump_until(lambda: controller.states()[-1:] == ["landed"], 8.0, "landed")


def heading_frame(truth) -> tuple[np.ndarray, np.ndarray]:
    yaw = truth["yaw"]
    return np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])


# -- the handshake -----------------------------------------------------------------------------------


def test_handshake_answers_as_the_drone_does(sim):
    with socket.create_connection(("127.0.0.1", sim.discovery_port), timeout=2.0) as tcp:
        tcp.sendall(json.dumps({"d2c_port": free_port(socket.SOCK_DGRAM), "controller_type": "computer", "controller_name": "x"}).encode())
        data = tcp.recv(4096)
    assert data.endswith(b"\0")
    answer = json.loads(data[:-1])
    assert answer["status"] == 0 and answer["c2d_port"] == sim.bebop()["c2d_port"]
    assert answer["arstream2_server_stream_port"] == 5004 and answer["arstream_fragment_size"] == 65000
    with socket.create_connection(("127.0.0.1", sim.discovery_port), timeout=2.0) as tcp:
        tcp.sendall(b"hello, drone")
        tcp.shutdown(socket.SHUT_WR)
        refused = json.loads(tcp.recv(4096).rstrip(b"\0"))
    assert refused["status"] != 0


# -- settings, states, sensors -------------------------------------------------------------------------


def test_settings_states_and_navdata(sim, controller):
    controller.send("common.Settings.AllSettings")
    controller.send("common.Common.AllStates")
    controller.pump_until(lambda: controller.named("AllStatesChanged"), 3.0, "AllStatesChanged")
    tilt, = controller.named("MaxTiltChanged")
    assert tilt.args == pytest.approx({"current": 15.0, "min": 5.0, "max": 30.0})
    assert controller.named("MaxRotationSpeedChanged")[0].args == pytest.approx({"current": 100.0, "min": 10.0, "max": 200.0})
    assert controller.named("MaxVerticalSpeedChanged")[0].args == pytest.approx({"current": 1.0, "min": 0.5, "max": 2.5})
    assert controller.named("AllSettingsChanged") and controller.states() == ["landed"]
    assert controller.named("BatteryStateChanged")[0].args["battery_percent"] <= 100
    # A setting changes, clamped to the Bebop 2's range, and the drone says so.
    controller.send("ardrone3.PilotingSettings.MaxTilt", current=20.0)
    controller.send("ardrone3.SpeedSettings.MaxRotationSpeed", current=1000.0)
    controller.pump_until(lambda: len(controller.named("MaxRotationSpeedChanged")) == 2, 3.0, "settings changed")
    assert controller.named("MaxTiltChanged")[-1].args["current"] == pytest.approx(20.0)
    assert controller.named("MaxRotationSpeedChanged")[-1].args["current"] == pytest.approx(200.0)
    assert sim.bebop()["settings"] == pytest.approx({"max_tilt_deg": 20.0, "max_rotation_speed_dps": 200.0,
                                                     "max_vertical_speed": 1.0})
    controller.send("ardrone3.PilotingSettings.MaxTilt", current=15.0)
    controller.send("ardrone3.SpeedSettings.MaxRotationSpeed", current=100.0)
    # Navdata at about 5 Hz, the heading in NED (clockwise from north; the world's x is east).
    controller.received.clear()
    controller.pump(2.0)
    speeds = controller.named("SpeedChanged")
    assert 7 <= len(speeds) <= 13
    truth = sim.truth()
    heading = controller.named("AttitudeChanged")[-1].args["yaw"]
    assert math.remainder(heading - (math.pi / 2 - truth["yaw"]), 2 * math.pi) == pytest.approx(0.0, abs=0.01)
    assert controller.named("AltitudeChanged")[-1].args["altitude"] == pytest.approx(0.0, abs=0.01)


# -- flying -----------------------------------------------------------------------------------------------


def test_takeoff_pcmd_signs_hold_and_landing(sim, controller):
    seconds = take_off(controller, sim)
    assert 1.2 <= seconds <= 4.0  # motors ramp, then the climb to about 1 m
    assert controller.states() == ["takingoff", "hovering"]
    assert sim.truth()["position"][2] == pytest.approx(1.0, abs=0.12)

    def flown(pcmd, duration=1.0):
        before = sim.truth()
        controller.pump(duration, pcmd)
        after = sim.truth()
        forward, left = heading_frame(before)
        d = np.subtract(after["position"], before["position"])
        return d[:2] @ forward, d[:2] @ left, d[2], math.remainder(after["yaw"] - before["yaw"], 2 * math.pi)

    fwd, lft, up, turn = flown({"pitch": 50})  # ardrone3.xml: positive pitch flies forward
    assert fwd > 0.25 and abs(lft) < 0.15 and abs(up) < 0.15
    assert "flying" in controller.states()
    controller.pump(1.0, {"flag": 0})  # flag 0: roll and pitch ignored, it holds its position
    assert np.hypot(*sim.truth()["velocity"][:2]) < 0.3 and controller.states()[-1] == "hovering"
    fwd, lft, up, turn = flown({"roll": 50})  # positive roll flies right
    assert lft < -0.25 and abs(fwd) < 0.15
    controller.pump(1.0, {"flag": 0})
    fwd, lft, up, turn = flown({"yaw": 50})  # positive yaw turns clockwise (seen from above)
    assert turn < -0.5
    fwd, lft, up, turn = flown({"gaz": 100})  # positive gaz climbs
    assert up > 0.4
    # The last PCMD is kept for about 0.25 s, then it hovers.
    controller.pcmd(pitch=50)
    time.sleep(0.1)
    kept = sim.truth()
    controller.pump(0.4)
    after = sim.truth()
    assert kept["command"][0] > 1.0 and kept["bebop"]["flying_state"] == "flying"
    assert after["command"][0] < 0.5 and after["bebop"]["flying_state"] == "hovering"
    # Flag-0 PCMDs with roll and pitch set do not tilt it.
    controller.pump(0.5, {"flag": 0, "pitch": 100, "roll": 100})
    assert abs(sim.truth()["command"][0]) < 1.0 and sim.bebop()["last_pcmd"]["flag"] == 0
    t0 = time.monotonic()
    land(controller, sim)
    assert time.monotonic() - t0 < 6.0
    assert controller.states()[-2:] == ["landing", "landed"]
    truth = sim.truth()
    assert truth["on_ground"] and not truth["motors"]


def test_the_pilots_land_button_and_emergency(sim, controller):
    assert sim.client.pilot("land") == {"ok": False, "message": "nothing to land: the Bebop is landed"}
    assert sim.client.pilot("manual")["ok"] is False
    take_off(controller, sim)
    assert sim.client.pilot("land")["ok"] is True
    controller.pump_until(lambda: controller.states()[-1] == "landing", 2.0, "landing by the pilot")
    controller.pump_until(lambda: sim.truth()["position"][2] < 0.8, 2.0, "coming down")
    controller.send("ardrone3.Piloting.Emergency")
    controller.pump(0.2)
    assert not sim.truth()["motors"] and controller.states()[-1] == "emergency"
    controller.pump_until(lambda: sim.truth()["on_ground"], 3.0, "on the floor")
    controller.pump_until(lambda: controller.states()[-1] == "landed", 3.0, "landed after the emergency")


def test_malformed_datagrams_are_dropped_and_counted(sim, controller):
    before = sim.bebop()["malformed_dropped"]
    rng = np.random.default_rng(3)
    for _ in range(10):  # in bursts, so that the kernel's receive buffer does not overflow
        for _ in range(50):
            controller.udp.sendto(b"\x04\x0b\x00\x03\x00\x00\x00" + rng.bytes(int(rng.integers(0, 30))), controller.drone)
        controller.pump(0.02)
    controller.udp.sendto(b"\x02\x0a", controller.drone)
    controller.send("common.Common.AllStates")
    controller.pump_until(lambda: controller.named("AllStatesChanged"), 3.0, "AllStatesChanged after garbage")
    assert sim.bebop()["malformed_dropped"] - before >= 450  # UDP may lose a few on a busy machine


def test_alerts_and_battery_from_the_side_channel_and_no_take_off_on_a_critical_battery(sim, controller):
    assert sim.client.fault("vehicle", "alert", state="too_much_angle")["ok"]
    controller.pump_until(lambda: controller.named("AlertStateChanged"), 2.0, "the alert")
    assert controller.named("AlertStateChanged")[-1].label("state") == "too_much_angle"
    assert not sim.client.fault("vehicle", "alert", state="bored")["ok"]
    assert not sim.client.fault("vehicle", "battery", percent=101)["ok"]
    try:
        assert sim.client.fault("vehicle", "battery", percent=15)["ok"]  # low: said, still flies
        controller.pump_until(lambda: controller.named("AlertStateChanged")[-1].label("state") == "low_battery", 2.0,
                              "the low-battery alert")
        assert controller.named("BatteryStateChanged")[-1].args["battery_percent"] == 15
        assert sim.client.fault("vehicle", "battery", percent=5)["ok"]  # critical: it stays on the ground
        controller.pump_until(lambda: controller.named("AlertStateChanged")[-1].label("state") == "critical_battery",
                              2.0, "the critical-battery alert")
        controller.send("ardrone3.Piloting.TakeOff")
        controller.pump(1.0)
        assert controller.states() == [] and sim.bebop()["flying_state"] == "landed"
        assert sim.bebop()["battery_percent"] == 5 and sim.bebop()["alert"] == "critical_battery"
    finally:
        sim.client.fault("vehicle", "battery", percent=100)
    controller.pump_until(lambda: controller.named("AlertStateChanged")[-1].label("state") == "none", 2.0,
                          "the alert cleared by a charged battery")


# -- the independent client ---------------------------------------------------------------------------------


@pytest.mark.skipif(not PYPARROT.exists(), reason=f"pyparrot peer venv missing ({PYPARROT}); run scripts/peers.sh")
def test_pyparrot_connects_reads_sensors_and_flies(sim):
    wait_until(lambda: sim.bebop()["flying_state"] == "landed", 10.0, what="landed")
    start = sim.truth()
    forward, _ = heading_frame(start)
    peer = subprocess.Popen([str(PYPARROT), str(ROOT / "tests/peers/pyparrot_fly.py"), str(sim.discovery_port),
                             str(free_port(socket.SOCK_DGRAM))],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    highest, farthest = 0.0, 0.0
    try:
        deadline = time.monotonic() + 40.0
        while peer.poll() is None and time.monotonic() < deadline:
            truth = sim.truth()
            highest = max(highest, truth["position"][2])
            farthest = max(farthest, float(np.subtract(truth["position"], start["position"])[:2] @ forward))
            time.sleep(0.1)
        output = peer.communicate(timeout=10.0)[0]
    finally:
        if peer.poll() is None:
            peer.kill()
    lines = [line for line in output.splitlines() if line.startswith("RESULT ")]
    assert lines, output[-3000:]
    report = json.loads(lines[-1][len("RESULT "):])
    assert report["connected"] is True
    landed = report["sensors_landed"]
    assert landed["FlyingStateChanged_state"] == "landed" and "SpeedChanged_speedX" in landed
    assert landed["AltitudeChanged_altitude"] == pytest.approx(0.0, abs=0.01)
    assert report["state_after_takeoff"] in ("hovering", "flying")
    flying = report["sensors_flying"]
    assert flying["AltitudeChanged_altitude"] > 0.7 and flying["AttitudeChanged_pitch"] < -0.05  # nose down
    assert report["state_after_landing"] == "landed"
    bebop = sim.bebop()
    assert bebop["controller_name"] == "pyparrot"
    assert bebop["pcmd_count"] >= 10 and bebop["last_pcmd"]["pitch"] == 50
    # The truth channel saw the flight pyparrot commanded: up, then forward along the heading.
    assert highest > 0.8 and farthest > 0.8
