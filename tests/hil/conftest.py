"""Hardware-in-the-loop fixtures: the daemon and a simulated vehicle, each its own process, talking over
the vehicle's real protocol on loopback; the camera as a real H.264 stream from the vehicle's process
(RTSP from the MAVLink vehicles; RTP to the daemon's UDP port, described by an SDP file, from the Bebop),
each frame carrying its render time (`--timecode`, read with [video] timecode = true), or, for a MAVLink
vehicle, from `follower sim camera` driven by the vehicle's MAVLink pose alone (`pose_camera`);
the operator over the daemon's ZMQ console; the truth (and the simulated pilot) over the vehicle's
side channel.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from follower.daemon.console import ConsoleClient, ConsoleTimeout
from follower.sim.vehicles.world import TruthClient
from tests.sockets import free_port

ROOT = Path(__file__).resolve().parents[2]
FOLLOWER = [sys.executable, "-m", "follower.cli"]
PROTOCOLS = ("ardupilot", "px4", "bebop")
# What docs/vehicles.md tells a user to set on the vehicle: PX4 without RC must hold (5) when our setpoints
# stop; the simulated PX4, as the real one, boots with 0 (position mode: without RC it lands).
VEHICLE_SETUP = {"px4": ("--param", "COM_OBL_RC_ACT=5")}
HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(items):
    """Every HIL test is marked `hil`. `make test` runs them on their own, one after another, after the
    rest of the suite: a flight keeps a 150 ms frame age and a 25 ms inference deadline, which a
    training test on the other core of a 2-core machine takes from it; and two flights at once would
    share the shipped configs' fixed ports. Under pytest-xdist they also keep to one worker."""
    for item in items:
        if HERE in item.path.parents:
            item.add_marker(pytest.mark.hil)
            item.add_marker(pytest.mark.xdist_group("hil"))


def wait_for(predicate, timeout: float, what: str, interval: float = 0.05):
    """Poll `predicate` until it returns something truthy; fail the test naming `what` on timeout."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(interval)
    pytest.fail(f"timed out after {timeout:g} s waiting for {what} (last: {last!r})")


def is_hover(name: str, fields: dict) -> bool:
    """Whether a movement command, as the vehicle received it (its name and decoded fields), is the
    daemon's hover. ArduPilot: SET_ATTITUDE_TARGET, zero roll and pitch, thrust 0.5 (hold altitude);
    PX4: zero velocity and yaw rate; Bebop: PCMD with flag 0. The policy's commands are never exactly
    level with exactly zero climb, and the Bebop's always carry flag 1."""
    if name == "ardrone3.Piloting.PCMD":
        return fields["flag"] == 0
    if name == "SET_ATTITUDE_TARGET":
        q = fields["q"]
        return abs(q[1]) < 1e-6 and abs(q[2]) < 1e-6 and abs(fields["thrust"] - 0.5) < 1e-6
    return max(abs(fields["vx"]), abs(fields["vy"]), abs(fields["vz"]), abs(fields["yaw_rate"])) < 1e-6


class Process:
    """A child process whose output goes to a log file (shown when a test fails)."""

    def __init__(self, name: str, args: list[str], log_dir: Path):
        self.name = name
        self.log = log_dir / f"{name}.log"
        self._out = open(self.log, "wb")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(args, cwd=ROOT, stdout=self._out, stderr=subprocess.STDOUT, env=env)

    def wait_line(self, text: str, timeout: float) -> str:
        def seen():
            if self.proc.poll() is not None:
                pytest.fail(f"{self.name} exited with {self.proc.returncode}:\n{self.tail()}")
            for line in self.log.read_text(errors="replace").splitlines():
                if line.startswith(text):
                    return line
            return None
        return wait_for(seen, timeout, f"{self.name} to print {text!r}")

    def tail(self, lines: int = 40) -> str:
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def stop(self, timeout: float = 10.0) -> int | None:
        self.signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        self._out.close()
        return self.proc.returncode


@dataclass
class Vehicle:
    protocol: str
    process: Process
    truth: TruthClient
    link_section: dict  # the daemon config's [link] for this vehicle
    video_section: dict  # the daemon config's [video] for this vehicle's camera
    camera: Process | None = None  # `follower sim camera`, when the vehicle has none of its own
    camera_truth: TruthClient | None = None  # its side channel

    def state(self) -> dict:
        return self.truth.truth()


# Ports are picked free (free_port) and bound by the child a moment later: another process on the machine
# may take one between the two. Such a start is tried again with other ports, never any other failure.
PORT_TAKEN = ("cannot listen on", "Address already in use", "cannot bind")


def start_vehicle(*args, **kwargs) -> Vehicle:
    """start_vehicle_once, tried again (up to three times in all) when a port it picked was taken meanwhile."""
    for attempt in range(3):
        try:
            return start_vehicle_once(*args, **kwargs)
        except pytest.fail.Exception as failure:
            if attempt == 2 or not any(words in str(failure) for words in PORT_TAKEN):
                raise


def start_vehicle_once(protocol: str, log_dir: Path, seed: int = 0, daemon_listens: bool = False,
                       user: str = "scripted", setup=None, pose_camera: bool = False) -> Vehicle:
    """A simulated vehicle process. MAVLink: the vehicle listens (udpin) and the daemon sends to it, or
    with `daemon_listens` the other way round, as SITL's --out does. `setup`: its own options (default
    VEHICLE_SETUP, as a user sets the vehicle up). `pose_camera` (MAVLink): the vehicle renders nothing;
    its video comes from `follower sim camera`, fed by the vehicle's second MAVLink endpoint (--mirror),
    as a user's SITL would be flown."""
    truth_endpoint = f"tcp://127.0.0.1:{free_port()}"
    pose_camera_process = camera_truth = None
    if protocol == "bebop":
        discovery, d2c = free_port(), free_port(socket.SOCK_DGRAM)
        listen = f"127.0.0.1:{discovery}"
        camera_port = free_port(socket.SOCK_DGRAM)  # the daemon's: it asks the vehicle to stream RTP there
        link = {"kind": "bebop", "host": "127.0.0.1", "discovery_port": discovery, "d2c_port": d2c,
                "stream_port": camera_port}
        sdp = log_dir / f"bebop-{camera_port}.sdp"
        camera = ["--camera-port", str(camera_port), "--sdp", str(sdp), "--timecode"]
        video = {"kind": "sdp", "url": str(sdp), "timecode": True}
    else:
        camera_port = free_port()
        camera = ["--camera-port", str(camera_port), "--timecode"]
        video = {"kind": "rtsp", "url": f"rtsp://127.0.0.1:{camera_port}/front", "timecode": True}
        if pose_camera:
            mirror = free_port(socket.SOCK_DGRAM)
            camera_truth = TruthClient(f"tcp://127.0.0.1:{free_port()}")
            pose_camera_process = Process(f"camera-{protocol}", FOLLOWER + [
                "sim", "camera", "--pose-from", f"udpin:127.0.0.1:{mirror}", "--camera-port", str(camera_port),
                "--seed", str(seed), "--user", user, "--truth", camera_truth.endpoint, "--timecode"], log_dir)
            camera = ["--mirror", f"udpout:127.0.0.1:{mirror}"]
        port = free_port(socket.SOCK_DGRAM)
        ours, theirs = ("udpin", "udpout") if daemon_listens else ("udpout", "udpin")
        listen = f"{theirs}:127.0.0.1:{port}"
        link = {"kind": "mavlink", "address": f"{ours}:127.0.0.1:{port}", "autopilot": protocol}
    process = Process(f"vehicle-{protocol}", FOLLOWER + [
        "sim", "vehicle", "--protocol", protocol, "--listen", listen, "--seed", str(seed),
        "--truth", truth_endpoint, *camera, "--user", user,
        *(VEHICLE_SETUP.get(protocol, ()) if setup is None else setup)], log_dir)
    try:
        process.wait_line("ready", timeout=60)
        if pose_camera_process is not None:
            pose_camera_process.wait_line("ready", timeout=60)
    except BaseException:  # pytest.fail: nothing is left running
        for p in (pose_camera_process, process):
            if p is not None:
                p.stop()
        raise
    return Vehicle(protocol, process, TruthClient(truth_endpoint), link, video, pose_camera_process, camera_truth)


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def write_config(path: Path, sections: dict[str, dict]) -> Path:
    lines = []
    for name, values in sections.items():
        lines.append(f"[{name}]")
        lines += [f"{key} = {_toml(value)}" for key, value in values.items()]
        lines.append("")
    path.write_text("\n".join(lines))
    return path


@dataclass
class Daemon:
    process: Process
    console: ConsoleClient
    config: Path

    def request(self, cmd: str, **args) -> dict:
        return self.console.request({"cmd": cmd, **args})

    def vehicle(self, action: str) -> dict:
        return self.request("vehicle", action=action)

    def status(self) -> dict:
        return self.request("status")


def start_daemon(vehicle: Vehicle, tmp_path: Path, policy: str = "a1", policies_dir: Path = ROOT / "policies") -> Daemon:
    command = f"tcp://127.0.0.1:{free_port()}"
    config = write_config(tmp_path / f"{vehicle.protocol}.toml", {
        "video": vehicle.video_section,
        "link": vehicle.link_section,
        "policies": {"dir": str(policies_dir), "load": [policy], "active": policy},
        "console": {"command": command, "status": f"tcp://127.0.0.1:{free_port()}", "unauthenticated_loopback": True},
        "log": {"dir": str(tmp_path / "flights"), "frames": False},
    })
    process = Process(f"daemon-{vehicle.protocol}", FOLLOWER + ["run", "--config", str(config)], tmp_path)
    console = ConsoleClient(command, timeout=2.0)
    daemon = Daemon(process, console, config)

    def answers():
        if process.proc.poll() is not None:
            pytest.fail(f"the daemon exited with {process.proc.returncode}:\n{process.tail()}")
        try:
            return daemon.status()
        except ConsoleTimeout:
            return None
    wait_for(answers, 60, "the daemon's console")
    return daemon


@pytest.fixture
def hil(tmp_path, request):
    """Start vehicles and daemons; stop them all at the end and show their logs if the test failed."""
    started: list[Process] = []
    daemons: list[Daemon] = []

    class Hil:
        def vehicle(self, protocol: str, seed: int = 0, daemon_listens: bool = False, user: str = "scripted",
                    setup=None, pose_camera: bool = False) -> Vehicle:
            v = start_vehicle(protocol, tmp_path, seed, daemon_listens, user, setup, pose_camera)
            started.extend(p for p in (v.camera, v.process) if p is not None)
            return v

        def daemon(self, vehicle: Vehicle, policy: str = "a1") -> Daemon:
            d = start_daemon(vehicle, tmp_path, policy)
            started.append(d.process)
            daemons.append(d)
            return d

    yield Hil()
    for d in daemons:
        d.console.close()  # a ZMQ context left to the garbage collector can hang pytest at exit
    for p in reversed(started):
        p.stop()
    report = getattr(request.node, "rep_call", None)
    if report is not None and report.failed:
        for p in started:
            print(f"----- {p.name} -----\n{p.tail()}")


@pytest.hookimpl(tryfirst=True, hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    setattr(item, "rep_" + rep.when, rep)


# -- link fault injection: a vehicle behind a UDP proxy (tests/hil/udp_proxy.py) -----------------------


def start_vehicle_behind_proxy(protocol: str, log_dir: Path, seed: int = 0, user: str = "scripted", **proxy_options):
    """A MAVLink vehicle (udpin) with a UdpProxy in front of it: the daemon's [link] sends to the proxy
    (udpout), which forwards both ways with whatever impairment a test switches on. (Vehicle, UdpProxy);
    the caller stops both (the `proxied` fixture does)."""
    from tests.hil.udp_proxy import UdpProxy

    if protocol not in ("ardupilot", "px4"):
        raise ValueError(f"{protocol}: the UDP proxy is for the MAVLink vehicles")
    vehicle = start_vehicle(protocol, log_dir, seed, user=user)
    vehicle_port = int(vehicle.link_section["address"].rsplit(":", 1)[1])
    proxy = UdpProxy(vehicle_port, seed=seed, **proxy_options).start()
    vehicle.link_section = {**vehicle.link_section, "address": f"udpout:127.0.0.1:{proxy.front_port}"}
    return vehicle, proxy


@pytest.fixture
def proxied(tmp_path, request):
    """`proxied(protocol, seed=0, user="scripted")` -> (Vehicle, UdpProxy): a vehicle behind a proxy, both
    stopped at the end (the vehicle's log shown if the test failed). Start its daemon with the `hil`
    fixture as usual."""
    started: list = []

    def start(protocol: str, seed: int = 0, user: str = "scripted", **proxy_options):
        vehicle, proxy = start_vehicle_behind_proxy(protocol, tmp_path, seed, user, **proxy_options)
        started.append((vehicle, proxy))
        return vehicle, proxy

    yield start
    for vehicle, proxy in reversed(started):
        proxy.stop()
        vehicle.process.stop()
    report = getattr(request.node, "rep_call", None)
    if report is not None and report.failed:
        for vehicle, proxy in started:
            print(f"----- {vehicle.process.name} (proxy {proxy.counters()}) -----\n{vehicle.process.tail()}")
