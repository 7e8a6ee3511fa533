"""`follower sim camera`: the simulated room and user rendered from the pose a MAVLink vehicle reports.

In-process, a simulated PX4 (sans-IO, on a virtual clock) and the camera's telemetry exchange bytes: the
camera asks for its streams, maps NED to the world, keeps its last pose through bad input. Over real
sockets, `follower sim vehicle --mirror` feeds `follower sim camera --pose-from` in another process, and
the camera's truth and pictures are checked against the vehicle's own.
"""

from __future__ import annotations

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

from follower.sim.vehicles.mavlink import mavlink
from follower.sim.vehicles.pose_camera import MAX_AHEAD, STREAM_HZ, PoseTelemetry, PoseWorld
from follower.sim.vehicles.px4 import SimPX4
from follower.sim.vehicles.world import TruthClient, VehicleWorld
from tests.sockets import free_port

ROOT = Path(__file__).resolve().parents[1]
FOLLOWER = [sys.executable, "-m", "follower.cli"]


class Exchange:
    """A simulated PX4 and the camera's telemetry wired together in this process, on a virtual clock."""

    def __init__(self, start=(0.0, 0.0, 0.0, 0.0)):
        self.world = VehicleWorld(0, start=start, on_ground=False, params=SimPX4.drone_params)
        self.vehicle = SimPX4(self.world, "udpin:127.0.0.1:0")
        self.telemetry = PoseTelemetry()
        self.t = 0.0

    def run(self, seconds: float, dt: float = 0.005) -> None:
        for _ in range(int(round(seconds / dt))):
            self.t = round(self.t + dt, 9)
            self.world.step_to(self.t)
            self.vehicle.update(self.t)
            for data in self.vehicle.outgoing(self.t):
                self.telemetry.receive(data, self.t)
            for data in self.telemetry.outgoing(self.t):
                self.vehicle.receive(data, self.t)

    def close(self):
        self.vehicle.close()


def test_the_telemetry_asks_for_its_streams_and_maps_the_vehicles_ned_pose_to_the_world():
    x = Exchange()
    try:
        s = x.vehicle.state
        s.position[:] = (1.0, 2.0, 1.5)  # world: 1 m east, 2 m north, 1.5 m up
        s.yaw, s.tilt[:] = 0.4, (0.05, -0.02)
        x.run(2.0)
        ids = (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
        assert all(x.vehicle.intervals[m] == pytest.approx(1.0 / STREAM_HZ) for m in ids)  # PX4's 15 and 1 Hz asked up
        rates = x.telemetry.rates()
        assert rates["ATTITUDE"] == pytest.approx(STREAM_HZ, rel=0.05)
        assert rates["LOCAL_POSITION_NED"] == pytest.approx(STREAM_HZ, rel=0.05)
        assert x.telemetry.vehicle == (1, mavlink.MAV_COMP_ID_AUTOPILOT1)
        assert x.telemetry.autopilot == "MAV_AUTOPILOT_PX4"
        pose = x.telemetry.pose()
        np.testing.assert_allclose(pose.position, s.position, atol=1e-3)  # LOCAL_POSITION_NED is float32
        assert pose.yaw == pytest.approx(s.yaw, abs=2e-3)
        np.testing.assert_allclose(pose.tilt, s.tilt, atol=2e-3)
        assert pose.time == pytest.approx(x.t, abs=1.0 / STREAM_HZ)
    finally:
        x.close()


def test_bad_or_missing_telemetry_keeps_the_last_pose_and_says_so():
    x = Exchange()
    try:
        x.run(2.0)
        before = x.telemetry.pose()
        late = int((before.time - 0.1) * 1000)
        vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        other = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
        nan = float("nan")
        t = x.telemetry
        assert not t.receive(vehicle.attitude_encode(2000, nan, 0.0, 0.0, 0.0, 0.0, 0.0).pack(vehicle), x.t)
        assert not t.receive(vehicle.local_position_ned_encode(2000, 0, 0, nan, 0, 0, 0).pack(vehicle), x.t)
        assert not t.receive(b"\xfd\x09garbage that is not MAVLink", x.t)
        assert not t.receive(other.local_position_ned_encode(2000, 5, 5, -5, 0, 0, 0).pack(other), x.t)
        assert not t.receive(vehicle.attitude_encode(late, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0).pack(vehicle), x.t)
        assert (t.rejected, t.malformed, t.ignored, t.reordered) == (2, 1, 1, 1)
        after = t.pose()
        np.testing.assert_array_equal(after.position, before.position)
        assert after.yaw == before.yaw and after.time == before.time
        # Silent: the world's time runs on for MAX_AHEAD, then waits for the vehicle, as in lockstep.
        assert t.vehicle_time(x.t + 5.0) == pytest.approx(before.time + MAX_AHEAD, abs=0.02)
        # A vehicle that restarts (its clock from 2 s back to 0.5 s): the world starts from its new time.
        t.receive(vehicle.attitude_encode(500, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(vehicle), x.t)
        assert t.restarts == 1 and t.pose() is None and t.vehicle_time(x.t) == pytest.approx(0.5)
    finally:
        x.close()


def test_the_world_holds_the_last_pose_and_counts_the_stale_frames():
    x = Exchange(start=(0.3, -0.2, 1.0, 0.5))
    try:
        x.run(0.5)
        world = PoseWorld(x.telemetry, seed=0, clock=lambda: x.t)
        world.pose_received()
        world.step_to(world.now())
        np.testing.assert_allclose(world.flight.drone.state.position, x.vehicle.state.position, atol=0.02)
        assert world.flight.drone.state.yaw == pytest.approx(0.5, abs=0.01)
        assert world.truth()["stale_frames"] == 0
        x.t += 0.25  # no telemetry meanwhile: the pose is held, and said to be old
        world.step_to(world.now())
        truth = world.truth()
        assert truth["stale_frames"] == 1 and truth["pose_age"] == pytest.approx(0.25, abs=0.03)
        assert truth["t"] == pytest.approx(truth["pose_time"] + MAX_AHEAD, abs=1e-6)  # it waits for the vehicle
        assert truth["position"] == pytest.approx(list(x.vehicle.state.position), abs=0.02)
        assert "command" not in truth and truth["head_world"]  # a camera's truth, not a vehicle's
    finally:
        x.close()


def test_the_room_can_be_placed_by_the_first_pose_whatever_the_sitls_home_and_heading():
    x = Exchange(start=(4.0, -3.0, 0.0, 2.0))
    try:
        x.run(0.5)
        world = PoseWorld(x.telemetry, seed=0, clock=lambda: x.t, first_pose=True)
        world.pose_received()
        s = world.flight.drone.state
        np.testing.assert_allclose([*s.position[:2], s.yaw], [-0.5, 0.0, 0.0], atol=0.01)  # the sim vehicles' start
        assert world.truth()["errors"]["distance"] == pytest.approx(0.0, abs=0.02)  # 1.5 m in front of the user
        x.vehicle.state.position[:2] += (math.cos(2.0), math.sin(2.0))  # 1 m along its heading
        x.vehicle.state.yaw = 2.3
        x.run(0.1)
        world.pose_received()
        np.testing.assert_allclose([*s.position[:2], s.yaw], [0.5, 0.0, 0.3], atol=0.02)
    finally:
        x.close()


# -- over real sockets, in their own processes ---------------------------------------------------------


class Child:
    """A `follower sim ...` process that says "ready" on stdout."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen(FOLLOWER + list(args), cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)

    def wait_ready(self, timeout: float = 60.0) -> None:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        line = self.proc.stdout.readline().strip() if ready else ""
        if line != "ready":
            self.proc.kill()
            pytest.fail(f"{self.proc.args[3:5]} did not say ready: {line!r} {self.proc.stderr.read()[-2000:]}")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(10)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(5)


def read_frame(url: str, timeout: float = 15.0) -> np.ndarray:
    import cv2

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        previous = os.environ.get("OPENCV_FFMPEG_CAPTURE_OPTIONS")
        os.environ["OPENCV_FFMPEG_CAPTURE_OPTIONS"] = "rtsp_transport;tcp"  # read when the capture opens
        try:
            capture = cv2.VideoCapture(url, cv2.CAP_FFMPEG)
        finally:
            if previous is None:
                del os.environ["OPENCV_FFMPEG_CAPTURE_OPTIONS"]
            else:
                os.environ["OPENCV_FFMPEG_CAPTURE_OPTIONS"] = previous
        try:
            for _ in range(10):  # a few frames in: past the first, which may be grey until a key frame
                ok, frame = capture.read()
            if ok:
                return frame
        finally:
            capture.release()
        time.sleep(0.2)
    pytest.fail(f"no frame from {url} in {timeout:g} s")


def gcs_messages(sock: socket.socket) -> list:
    """Everything queued on `sock`, decoded."""
    sock.setblocking(False)
    out = []
    while True:
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return out
        parser = mavlink.MAVLink(None)
        out += [m for m in parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


def wait(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := predicate():
            return value
        time.sleep(0.05)
    pytest.fail(f"timed out waiting for {what}")


def test_sim_camera_renders_from_a_simulated_px4s_mavlink_pose_only():
    link_port, mirror_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    camera_port, own_camera_port = free_port(), free_port()
    camera_truth, vehicle_truth = (f"tcp://127.0.0.1:{free_port()}" for _ in range(2))
    camera = Child("sim", "camera", "--pose-from", f"udpin:127.0.0.1:{mirror_port}", "--camera-port",
                   str(camera_port), "--user", "still", "--truth", camera_truth)
    vehicle = Child("sim", "vehicle", "--protocol", "px4", "--listen", f"udpin:127.0.0.1:{link_port}",
                    "--mirror", f"udpout:127.0.0.1:{mirror_port}", "--user", "still", "--truth", vehicle_truth,
                    "--camera-port", str(own_camera_port), "--param", "MIS_TAKEOFF_ALT=1.2")
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        camera.wait_ready()
        vehicle.wait_ready()
        cam, veh = TruthClient(camera_truth), TruthClient(vehicle_truth)
        # Take off, as a ground station on the vehicle's main link: the camera only listens to its mirror.
        gcs.bind(("127.0.0.1", 0))
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        for command, params in ((mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,)), (mavlink.MAV_CMD_NAV_TAKEOFF, ())):
            p = [float(v) for v in params] + [0.0] * (6 - len(params)) + [math.nan]
            gcs.sendto(mav.command_long_encode(1, 1, command, 0, *p).pack(mav), ("127.0.0.1", link_port))
            time.sleep(0.1)
        wait(lambda: veh.truth()["position"][2] > 1.0 and cam.truth()["position"][2] > 1.0, 15, "the take-off")

        c, v = cam.truth(), veh.truth()
        assert c["vehicle"] == [1, 1] and c["autopilot"] == "MAV_AUTOPILOT_PX4"
        assert c["malformed"] == c["rejected"] == 0
        # The camera's own requests reached the vehicle through its mirror ...
        assert v["streams"]["30"] == v["streams"]["32"] == STREAM_HZ and c["rates"]["LOCAL_POSITION_NED"] > 30
        # ... and the main link kept its peer: it got its acknowledgements and the streams, at that rate.
        heard = gcs_messages(gcs)
        acks = {m.command: m.result for m in heard if m.get_type() == "COMMAND_ACK" and m.target_system == 255}
        assert acks == {mavlink.MAV_CMD_COMPONENT_ARM_DISARM: 0, mavlink.MAV_CMD_NAV_TAKEOFF: 0}
        boot = [m.time_boot_ms for m in heard if m.get_type() == "ATTITUDE"]
        # the last second of them: most arrive (a loaded machine delays some; the rate in force is asserted above)
        assert sum(b > boot[-1] - 1000 for b in boot) >= 0.5 * STREAM_HZ
        # The camera's time is the vehicle's, and its drone is where the vehicle's truth has it then.
        assert c["t"] == pytest.approx(v["t"], abs=0.1)
        expected = np.array(v["position"]) + np.array(v["velocity"]) * (c["t"] - v["t"])
        np.testing.assert_allclose(c["position"], expected, atol=0.03)
        assert c["yaw"] == pytest.approx(v["yaw"], abs=0.01)
        np.testing.assert_allclose(c["head_world"], v["head_world"], atol=1e-6)  # the same user
        assert c["errors"]["distance"] == pytest.approx(v["errors"]["distance"], abs=0.05)

        # Its pictures are the vehicle's own camera's: the same room, user and pose.
        ours = read_frame(f"rtsp://127.0.0.1:{camera_port}/front").astype(np.float64)
        theirs = read_frame(f"rtsp://127.0.0.1:{own_camera_port}/front").astype(np.float64)
        assert ours.shape == theirs.shape == (120, 216, 3) and ours.std() > 10.0
        difference = np.abs(ours - theirs).mean()
        print(f"\nmean absolute difference between the two cameras' frames: {difference:.2f}")
        assert difference < 8.0
    finally:
        gcs.close()
        assert vehicle.stop() == 0
        assert camera.stop() == 0


@pytest.mark.parametrize("args, message", [
    (["--pose-from", "udpin:192.168.1.2:14551", "--camera-port", "8554"], "loopback"),
    (["--pose-from", "tcp:127.0.0.1:5760", "--camera-port", "8554"], "udpin"),
    (["--pose-from", "udpin:127.0.0.1:14551"], "--camera-port"),
])
def test_the_camera_command_refuses_bad_arguments_in_one_line(args, message):
    out = subprocess.run(FOLLOWER + ["sim", "camera", *args], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and out.stdout == ""
    assert len(out.stderr.strip().splitlines()) == 1 and message in out.stderr
