"""The ROS bag importer on real ROS 1 bags that the tests write with rosbags from known poses."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("h5py")

from rosbags.rosbag1 import Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from follower.cli import main  # noqa: E402
from follower.core.controller import control  # noqa: E402
from follower.learn.bags import (  # noqa: E402
    BagError,
    ImportOptions,
    import_bags,
    quaternion_yaw,
    read_bag,
    session_number,
)
from follower.dataset import Dataset  # noqa: E402
from follower.video.preprocess import preprocess  # noqa: E402

TS = get_typestore(Stores.ROS1_NOETIC)
T = TS.types
T0 = 1_600_000_000 * 10**9  # record time of the first message (ns)
IMAGE = "/bebop/image_raw/compressed"
HEAD = "/optitrack/head"
DRONE = "/optitrack/bebop"
MOCAP = "/bebop/mocap_odom"
ODOM = "/bebop/odom"
ALL_TOPICS = (IMAGE, HEAD, DRONE, MOCAP, ODOM)


# --- writing real bags ----------------------------------------------------------------------------


def _header(t_ns: int, frame: str):
    stamp = T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
    return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)


def _quat(yaw: float, roll: float = 0.0):
    # q = q_yaw * q_roll (yaw about z, then roll about the body x)
    cy, sy, cr, sr = math.cos(yaw / 2), math.sin(yaw / 2), math.cos(roll / 2), math.sin(roll / 2)
    return T["geometry_msgs/msg/Quaternion"](x=cy * sr, y=sy * sr, z=sy * cr, w=cy * cr)


def _pose(position, yaw, roll=0.0):
    return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](*map(float, position)),
                                      orientation=_quat(yaw, roll))


def pose_msg(stamp, position, yaw, roll=0.0):
    return T["geometry_msgs/msg/PoseStamped"](header=_header(stamp, "World"), pose=_pose(position, yaw, roll))


def odom_msg(stamp, velocity, *, position=(0, 0, 0), yaw=0.0, frame="World", child="World"):
    v = T["geometry_msgs/msg/Vector3"](*map(float, velocity))
    zero = T["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0)
    cov = np.zeros(36, dtype=np.float64)
    return T["nav_msgs/msg/Odometry"](
        header=_header(stamp, frame),
        child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(position, yaw), covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](v, zero), covariance=cov),
    )


def jpeg(bgr: np.ndarray) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.reshape(-1)


def image_msg(stamp, data: np.ndarray):
    return T["sensor_msgs/msg/CompressedImage"](header=_header(stamp, "camera"), format="jpeg", data=data)


def write_bag(path: Path, messages) -> Path:
    """messages: (topic, record time ns, message). Written in record-time order, as rosbag record does."""
    with Writer(path) as w:
        conns = {}
        for topic, t, msg in sorted(messages, key=lambda m: (m[1], m[0])):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=TS)
            w.write(conns[topic], t, TS.serialize_ros1(msg, msg.__msgtype__))
    return path


def ns(seconds: float) -> int:
    return T0 + int(round(seconds * 1e9))


def _frame(color_bgr) -> np.ndarray:
    img = np.zeros((360, 640, 3), dtype=np.uint8)
    img[:] = color_bgr
    cv2.rectangle(img, (100, 80), (220, 200), (255, 255, 255), -1)  # some structure for the JPEG
    return img


# Three 1-second segments with static, known geometry. Angles in radians, world frame (z up).
SEGMENTS = [
    # Drone at (1, 2, 1) facing +x; the user 2 m in front, 0.7 m higher, facing the drone (yaw pi).
    dict(drone=((1.0, 2.0, 1.0), 0.0), head=((3.0, 2.0, 1.7), math.pi), v_world=(0.4, 0.0, 0.1),
         odom=(0.35, 0.02), color=(0, 0, 255),
         pose=(2.0, 0.0, 0.7, 0.0), velocity=(0.4, 0.0)),
    # Drone rotated by 90 degrees (facing +y); the user 2 m in front and 1 m to its left (world -x),
    # head yawed 0.3 rad counter-clockwise from facing the drone (facing would be yaw -pi/2).
    dict(drone=((0.0, 0.0, 1.2), math.pi / 2), head=((-1.0, 2.0, 1.6), -math.pi / 2 + 0.3),
         v_world=(0.0, 0.5, 0.0), odom=(0.48, -0.01), color=(0, 255, 0),
         pose=(2.0, 1.0, 0.4, 0.3), velocity=(0.5, 0.0)),
    # Drone facing -y (yaw -90 degrees), the user 1.5 m in front and 0.5 m to its right (world -x),
    # head yawed clockwise by 0.5 rad from facing; the drone moves along world -x = its right.
    dict(drone=((0.0, 0.0, 1.0), -math.pi / 2), head=((-0.5, -1.5, 1.8), math.pi / 2 - 0.5),
         v_world=(-0.3, 0.0, 0.0), odom=(0.01, -0.28), color=(255, 0, 0),
         pose=(1.5, -0.5, 0.8, -0.5), velocity=(0.0, -0.3)),
]


def scene_messages(*, skip=(), mocap_body_frame=False, mocap_hz=50):
    msgs = []
    for k, seg in enumerate(SEGMENTS):
        (dp, dyaw), (hp, hyaw) = seg["drone"], seg["head"]
        for i in range(mocap_hz):
            t = ns(k + i / mocap_hz)
            msgs.append((HEAD, t, pose_msg(t, hp, hyaw)))
            msgs.append((DRONE, t, pose_msg(t, dp, dyaw)))
            if mocap_body_frame:
                # the same velocity, expressed in the body frame (child_frame_id = the drone)
                c, s = math.cos(dyaw), math.sin(dyaw)
                vx, vy, vz = seg["v_world"]
                v_body = (c * vx + s * vy, -s * vx + c * vy, vz)
                msgs.append((MOCAP, t, odom_msg(t, v_body, position=dp, yaw=dyaw, child="bebop")))
            else:
                msgs.append((MOCAP, t, odom_msg(t, seg["v_world"], position=dp, yaw=dyaw)))
        for i in range(5):
            t = ns(k + 0.1 + i / 5)
            msgs.append((ODOM, t, odom_msg(t, (*seg["odom"], 0.0), frame="odom", child="base_link")))
        data = jpeg(_frame(seg["color"]))
        for i in range(30):
            t = ns(k + 0.011 + i / 30)
            msgs.append((IMAGE, t, image_msg(t, data)))
    return [m for m in msgs if m[0] not in skip]


@pytest.fixture(scope="module")
def scene_bag(tmp_path_factory) -> Path:
    return write_bag(tmp_path_factory.mktemp("bags") / "session_03.bag", scene_messages())


def segment_of(t: np.ndarray) -> np.ndarray:
    """Which 1-second segment a frame's time (since the first frame) falls in."""
    return np.floor(t + 1e-6).astype(int)


# --- conversions -----------------------------------------------------------------------------------


def test_known_poses_theta_and_velocity(scene_bag):
    session, summary = read_bag(scene_bag)
    assert len(session) == 90 and summary.frames_total == 90 and summary.frames_kept == 90
    assert session.t[0] == 0.0 and np.allclose(np.diff(session.t), 1 / 30, atol=1e-6)
    seg = segment_of(session.t)
    assert np.bincount(seg).tolist() == [30, 30, 30]
    for k, expected in enumerate(SEGMENTS):
        rows = seg == k
        np.testing.assert_allclose(session.pose[rows], np.tile(expected["pose"], (30, 1)), atol=1e-5)
        np.testing.assert_allclose(session.velocity[rows], np.tile(expected["velocity"], (30, 1)), atol=1e-5)
        np.testing.assert_allclose(session.odom[rows], np.tile(expected["odom"], (30, 1)), atol=1e-6)


def test_sign_conventions(scene_bag):
    session, _ = read_bag(scene_bag)
    seg = segment_of(session.t)
    first, second, third = (session.pose[seg == k][0] for k in range(3))
    assert abs(first[3]) < 1e-5  # facing the drone -> theta = 0
    assert second[1] > 0.9  # user to the drone's left -> y > 0
    assert second[3] > 0.29  # head turned counter-clockwise -> theta > 0
    assert third[1] < -0.4 and third[3] < -0.49  # to the right, turned clockwise
    # Moving along the world's +y while facing +y is moving forward in the yaw frame.
    assert session.velocity[seg == 1][0] == pytest.approx([0.5, 0.0], abs=1e-5)


def test_labels_are_controller_c(scene_bag):
    session, _ = read_bag(scene_bag)
    expected = control(session.pose.astype(np.float64), session.velocity.astype(np.float64))
    np.testing.assert_allclose(session.control, expected, atol=1e-5)
    # and with the known poses directly: the yaw-rate label turns towards the head
    seg = segment_of(session.t)
    assert session.control[seg == 1][0][3] == pytest.approx(min(math.atan2(1.0, 2.0) / 0.5, 2.0), abs=1e-5)


def test_images_decoded_resized_and_rgb(scene_bag):
    session, _ = read_bag(scene_bag)
    assert session.image.shape == (90, 60, 108, 3) and session.image.dtype == np.uint8
    seg = segment_of(session.t)
    # BGR (0, 0, 255) in the bag is red: stored RGB images have a dominant first channel
    corner = session.image[seg == 0][0][50:, 80:].reshape(-1, 3).mean(axis=0)
    assert corner[0] > 200 and corner[1] < 40 and corner[2] < 40
    corner = session.image[seg == 2][0][50:, 80:].reshape(-1, 3).mean(axis=0)
    assert corner[2] > 200 and corner[0] < 40
    # exactly the project's single resize applied to OpenCV's decode
    reference = preprocess(cv2.imdecode(jpeg(_frame(SEGMENTS[1]["color"])), cv2.IMREAD_COLOR), color="bgr")
    np.testing.assert_array_equal(session.image[seg == 1][0], reference)


def test_corrupt_frames_and_lost_tracking_are_dropped_and_counted(tmp_path):
    msgs = scene_messages()
    images = [i for i, m in enumerate(msgs) if m[0] == IMAGE]
    for i in images[5:8]:  # three frames whose JPEG is garbage
        topic, t, _ = msgs[i]
        msgs[i] = (topic, t, image_msg(t, np.frombuffer(b"\xff\xd8 not a jpeg", dtype=np.uint8)))
    for i, (topic, t, msg) in enumerate(msgs):  # head tracking lost (zero quaternion) in [1.5, 1.6) s
        if topic == HEAD and ns(1.5) <= t < ns(1.6):
            lost = pose_msg(t, (0, 0, 0), 0.0)
            lost.pose.orientation = T["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 0.0)
            msgs[i] = (topic, t, lost)
    session, summary = read_bag(write_bag(tmp_path / "bad_frames.bag", msgs))
    assert summary.dropped["corrupt_image"] == 3
    lost_frames = sum(1 for i in range(30) if 1.5 - 0.01 <= 1 + 0.011 + i / 30 < 1.6 - 0.01)
    assert summary.dropped["invalid"] == lost_frames > 0
    assert len(session) == 90 - 3 - lost_frames
    assert np.all(np.abs(session.pose[:, 0] - 1.75) < 0.26)  # no (0, 0, 0) head slipped through


def test_body_frame_mocap_twist_is_rotated(tmp_path):
    bag = write_bag(tmp_path / "body.bag", scene_messages(mocap_body_frame=True))
    session, _ = read_bag(bag)
    assert session.attrs["mocap_twist_frame"] == "body"
    seg = segment_of(session.t)
    for k, expected in enumerate(SEGMENTS):
        np.testing.assert_allclose(session.velocity[seg == k], np.tile(expected["velocity"], (30, 1)), atol=1e-5)


def test_quaternion_yaw_ignores_roll_and_scale():
    q = _quat(0.7, roll=0.2)
    assert quaternion_yaw([q.x, q.y, q.z, q.w]) == pytest.approx(0.7, abs=1e-12)
    assert quaternion_yaw([2 * q.x, 2 * q.y, 2 * q.z, 2 * q.w]) == pytest.approx(0.7, abs=1e-12)
    assert quaternion_yaw([0, 0, math.sin(-1.4), math.cos(-1.4)]) == pytest.approx(-2.8, abs=1e-12)


# --- matching in time ------------------------------------------------------------------------------


def timing_messages(rng):
    """Values that encode their own record time: head x = 1 + t, mocap vx = t, odom vx = t.

    Header stamps are 7 s off the record times, so a match by stamp would be visibly wrong.
    The mocap topic has a 0.6 s hole, so some frames have no mocap match within 0.1 s.
    """
    msgs = []
    mocap_t = np.arange(0, 3.0, 0.02) + rng.uniform(-0.004, 0.004, 150)
    mocap_t = np.sort(mocap_t[(mocap_t < 1.0) | (mocap_t >= 1.6)])
    pose_t = np.sort(np.arange(0, 3.0, 0.01) + rng.uniform(-0.002, 0.002, 300))
    odom_t = np.sort(np.arange(0.05, 3.0, 0.2) + rng.uniform(-0.02, 0.02, 15))
    image_t = np.sort(np.arange(0.02, 2.98, 1 / 30) + rng.uniform(-0.006, 0.006, 89))
    off = 7 * 10**9
    for t in pose_t:
        msgs.append((HEAD, ns(t), pose_msg(ns(t) + off, (1.0 + t, 0.0, 1.5), math.pi)))
        msgs.append((DRONE, ns(t), pose_msg(ns(t) + off, (0.0, 0.0, 1.0), 0.0)))
    for t in mocap_t:
        msgs.append((MOCAP, ns(t), odom_msg(ns(t) + off, (t, 0.0, 0.0))))
    for t in odom_t:
        msgs.append((ODOM, ns(t), odom_msg(ns(t) + off, (t, 0.0, 0.0), frame="odom", child="base_link")))
    data = jpeg(_frame((40, 40, 40)))
    for t in image_t:
        msgs.append((IMAGE, ns(t), image_msg(ns(t) + off, data)))
    times = {k: np.array([(ns(t) - T0) / 1e9 for t in v]) for k, v in
             dict(pose=pose_t, mocap=mocap_t, odom=odom_t, image=image_t).items()}
    return msgs, times


def test_nearest_record_time_matching_and_dropping(tmp_path):
    msgs, times = timing_messages(np.random.default_rng(1))
    bag = write_bag(tmp_path / "timing.bag", msgs)
    session, summary = read_bag(bag, ImportOptions(max_gap=0.1, max_odom_gap=0.25))

    img = times["image"]
    mocap_gap = np.abs(img[:, None] - times["mocap"][None, :]).min(axis=1)
    expected_drop = mocap_gap > 0.1
    assert 10 < expected_drop.sum() < 20
    assert summary.dropped[MOCAP] == expected_drop.sum()
    assert summary.frames_total == len(img) and len(session) == len(img) - expected_drop.sum()
    assert session.attrs["frames_dropped"] == expected_drop.sum()

    kept = img[~expected_drop]
    np.testing.assert_allclose(session.t, kept - img[0], atol=1e-9)

    def nearest(ref):
        return ref[np.abs(kept[:, None] - ref[None, :]).argmin(axis=1)]

    np.testing.assert_allclose(session.pose[:, 0], 1.0 + nearest(times["pose"]), atol=1e-6)
    np.testing.assert_allclose(session.velocity[:, 0], nearest(times["mocap"]), atol=1e-6)
    np.testing.assert_allclose(session.odom[:, 0], nearest(times["odom"]), atol=1e-6)
    # the recorded gaps are the largest over the kept frames
    assert summary.max_gap[MOCAP] == pytest.approx(mocap_gap[~expected_drop].max(), abs=1e-9)
    assert summary.max_gap[MOCAP] <= 0.1

    # "held" odometry: the latest message at or before the frame, as the drone sees it in flight
    held, _ = read_bag(bag, ImportOptions(odom_match="held", max_odom_gap=0.3))
    before = np.array([times["odom"][times["odom"] <= t].max() if (times["odom"] <= t).any() else np.nan
                       for t in img])
    ok = np.isfinite(before) & (img - before <= 0.3) & ~expected_drop
    assert ok.sum() < (~expected_drop).sum()  # the first frames have no odometry yet
    assert len(held) == ok.sum()
    np.testing.assert_allclose(held.odom[:, 0], before[ok], atol=1e-6)


# --- files, CLI and errors -------------------------------------------------------------------------


def test_import_directory_writes_dataset_with_test_split(tmp_path, scene_bag):
    bags = tmp_path / "bags"
    bags.mkdir()
    (bags / "session_03.bag").write_bytes(scene_bag.read_bytes())
    write_bag(bags / "session_07.bag", scene_messages())
    (bags / "notes.txt").write_text("not a bag")
    out = tmp_path / "real.h5"
    report = import_bags(bags, out)
    assert [s.name for s in report.sessions] == ["session_03", "session_07"]
    assert report.test_sessions == ["session_03"]
    with Dataset(out) as ds:
        assert ds.sessions == ["session_03", "session_07"]
        assert ds.test_sessions() == ["session_03"]
        assert len(ds) == 180
        s = ds.session("session_07")
        assert s.attrs["source_bag"] == "session_07.bag"
        assert s.attrs["frames_total"] == 90 and s.attrs["frames_kept"] == 90
        assert set(json.loads(s.attrs["max_gap_s"])) == set(ALL_TOPICS[1:])
        np.testing.assert_allclose(s.pose[s.t < 0.9], np.tile(SEGMENTS[0]["pose"], (27, 1)), atol=1e-5)
    # an explicit split by number overrides the paper's
    out2 = tmp_path / "real2.h5"
    assert import_bags(bags, out2, test_sessions=[7]).test_sessions == ["session_07"]
    assert not (tmp_path / "real2.h5.partial").exists()


def test_session_numbers():
    assert session_number("session_03") == 3
    assert session_number("15") == 15
    assert session_number("user4_2018") == 4
    assert session_number("s6-recording") == 6
    assert session_number("2018-05-03-14-22-11") is None


def test_cli_import(tmp_path, scene_bag):
    out = tmp_path / "cli.h5"
    proc = subprocess.run(
        [sys.executable, "-m", "follower.cli", "data", "import-bags", str(scene_bag), "--out", str(out),
         "--test-sessions", "3", "--max-gap", "0.05"],
        capture_output=True, text=True, timeout=60, cwd=Path(__file__).resolve().parents[1],
    )
    assert proc.returncode == 0, proc.stderr
    assert "session_03: 90/90 frames" in proc.stdout
    with Dataset(out) as ds:
        assert ds.test_sessions() == ["session_03"]
        assert json.loads(ds.attrs["importer_options"])["max_gap"] == 0.05


def _cli_error(capsys, *argv) -> str:
    rc = main(["data", "import-bags", *map(str, argv)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    return err


def test_missing_topic_names_the_topic(tmp_path, capsys):
    bag = write_bag(tmp_path / "no_odom.bag", scene_messages(skip=(ODOM,)))
    with pytest.raises(BagError, match="/bebop/odom"):
        read_bag(bag)
    err = _cli_error(capsys, bag, "--out", tmp_path / "x.h5", "--no-progress")
    assert "no_odom.bag" in err and "missing topic /bebop/odom" in err
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.h5.partial").exists()
    # in a directory, every bag's topics are checked before any bag is decoded
    d = tmp_path / "dir"
    d.mkdir()
    write_bag(d / "a.bag", scene_messages())
    write_bag(d / "b.bag", scene_messages(skip=(HEAD,)))
    decoded = []
    with pytest.raises(BagError, match=r"b\.bag: missing topic /optitrack/head"):
        import_bags(d, tmp_path / "y.h5", on_session=decoded.append)
    assert decoded == [] and not (tmp_path / "y.h5").exists()


def test_garbage_and_truncated_bags(tmp_path, capsys, scene_bag):
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(np.random.default_rng(0).bytes(5000))
    err = _cli_error(capsys, garbage, "--out", tmp_path / "x.h5", "--no-progress")
    assert "garbage.bag" in err and "not a readable ROS 1 bag" in err

    truncated = tmp_path / "truncated.bag"
    truncated.write_bytes(scene_bag.read_bytes()[: scene_bag.stat().st_size // 2])
    err = _cli_error(capsys, truncated, "--out", tmp_path / "x.h5", "--no-progress")
    assert "truncated.bag" in err

    empty = tmp_path / "empty.bag"
    empty.write_bytes(b"")
    assert "empty.bag" in _cli_error(capsys, empty, "--out", tmp_path / "x.h5", "--no-progress")
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.h5.partial").exists()

    # a good bag after a bad one: nothing is written at all (one file, complete or none)
    d = tmp_path / "mixed"
    d.mkdir()
    (d / "a.bag").write_bytes(scene_bag.read_bytes())
    (d / "b.bag").write_bytes(b"#ROSBAG V2.0\nrubbish")
    err = _cli_error(capsys, d, "--out", tmp_path / "mixed.h5", "--no-progress")
    assert "b.bag" in err
    assert not (tmp_path / "mixed.h5").exists() and not (tmp_path / "mixed.h5.partial").exists()


def test_unwritable_output(tmp_path, capsys, scene_bag):
    err = _cli_error(capsys, scene_bag, "--out", tmp_path / "missing" / "real.h5", "--no-progress")
    assert "real.h5" in err and "does not exist" in err
    err = _cli_error(capsys, scene_bag, "--out", tmp_path, "--no-progress")
    assert str(tmp_path) in err and "is a directory" in err
    # a place no one can create files in, not even root: the write itself fails
    err = _cli_error(capsys, scene_bag, "--out", "/proc/follower-test.h5", "--no-progress")
    assert "/proc/follower-test.h5" in err and "cannot write" in err


def test_missing_source(tmp_path, capsys):
    err = _cli_error(capsys, tmp_path / "nothing", "--out", tmp_path / "x.h5")
    assert "nothing" in err
    err = _cli_error(capsys, tmp_path, "--out", tmp_path / "x.h5")
    assert "holds no .bag files" in err
