"""Import the authors' ROS 1 bags into the project's dataset schema (follower.dataset).

One bag is one recording session (one user). Every camera frame is one sample; each other topic is
matched to it by the nearest *record* time (the time the bag recorder received the message, as the
authors did), and a frame is dropped, and counted, when a match is farther than the allowed gap.

Topics (see docs/import-bags.md for the assumptions behind each):

    /bebop/image_raw/compressed  sensor_msgs/CompressedImage   JPEG camera frame, about 30 Hz
    /optitrack/head              geometry_msgs/PoseStamped     head pose, world frame
    /optitrack/bebop             geometry_msgs/PoseStamped     drone pose, world frame
    /bebop/mocap_odom            nav_msgs/Odometry             drone velocity from motion capture
    /bebop/odom                  nav_msgs/Odometry             optical-flow odometry, about 5 Hz, yaw frame

Conventions (those of follower.sim.state and the labels): the head pose is expressed in the drone's yaw-only frame,
x forward, y left, z up:

    (x, y)  = R(-yaw_drone) (p_head - p_drone)_xy
    z       = z_head - z_drone
    theta   = wrap(yaw_head - yaw_drone - pi)      0 when the user faces the drone

odom = (vx, vy) of /bebop/odom as published; velocity = the motion-capture velocity rotated into the
yaw frame; control = follower.core.controller.control(pose, velocity).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from follower.core.controller import control
from follower.core.types import IMAGE_SHAPE, world_to_yaw, wrap_angle
from follower.dataset import DatasetError, Session, write_dataset
from follower.video.preprocess import RESIZE, preprocess

IMPORTER_VERSION = "1"

# role -> (topic, message type as rosbags names it)
TOPICS: dict[str, tuple[str, str]] = {
    "image": ("/bebop/image_raw/compressed", "sensor_msgs/msg/CompressedImage"),
    "head": ("/optitrack/head", "geometry_msgs/msg/PoseStamped"),
    "drone": ("/optitrack/bebop", "geometry_msgs/msg/PoseStamped"),
    "mocap": ("/bebop/mocap_odom", "nav_msgs/msg/Odometry"),
    "odom": ("/bebop/odom", "nav_msgs/msg/Odometry"),
}

# The sessions the paper used for testing.
PAPER_TEST_SESSIONS = (3, 4, 6, 15)


class BagError(Exception):
    """A bag (or output) that cannot be imported; the message names the file and, where it applies, the topic."""


@dataclass(frozen=True)
class ImportOptions:
    """How frames are matched and converted.

    max_gap:       largest |t_frame - t_match| (s) accepted for the motion-capture topics (head, drone,
                   mocap_odom), which run at 100 Hz or more.
    max_odom_gap:  the same for /bebop/odom; it runs at about 5 Hz, so the nearest message is up to
                   0.1 s away by construction and a stricter limit would drop most frames.
    odom_match:    "nearest" (as the paper: nearest record time, may look up to half a period ahead)
                   or "held" (the latest message at or before the frame, as the drone sees it in flight).
    mocap_twist_frame: frame of the /bebop/mocap_odom twist: "world", "body", or "auto" (REP-103
                   rule: the twist is in child_frame_id; an empty child_frame_id or one equal to
                   header.frame_id means the world frame).
    head_yaw_offset: added to the head's yaw (rad), for a head rigid body whose x axis does not point
                   out of the face.
    """

    max_gap: float = 0.1
    max_odom_gap: float = 0.25
    odom_match: str = "nearest"
    mocap_twist_frame: str = "auto"
    head_yaw_offset: float = 0.0

    def __post_init__(self) -> None:
        if not (self.max_gap > 0 and self.max_odom_gap > 0):
            raise ValueError(f"max gaps must be positive, got {self.max_gap}, {self.max_odom_gap}")
        if self.odom_match not in ("nearest", "held"):
            raise ValueError(f"odom_match must be 'nearest' or 'held', got {self.odom_match!r}")
        if self.mocap_twist_frame not in ("auto", "world", "body"):
            raise ValueError(f"mocap_twist_frame must be 'auto', 'world' or 'body', got {self.mocap_twist_frame!r}")


@dataclass
class BagSummary:
    """What happened to one bag."""

    name: str
    path: Path
    frames_total: int
    frames_kept: int
    dropped: dict[str, int] = field(default_factory=dict)
    max_gap: dict[str, float] = field(default_factory=dict)


@dataclass
class ImportReport:
    out: Path
    sessions: list[BagSummary]
    test_sessions: list[str]
    missing_test: list[str]

    @property
    def frames(self) -> int:
        return sum(s.frames_kept for s in self.sessions)


# ---------------------------------------------------------------------------------------------------
# Pure geometry (vectorised)


def quaternion_yaw(q) -> np.ndarray:
    """Yaw (rotation about world z, rad) of quaternions (..., 4) in ROS order (x, y, z, w).

    The z-y-x (yaw-pitch-roll) Euler yaw, atan2(2(wz + xy), w² + x² - y² - z²): it does not need
    unit quaternions and is exact for the yaw-only ones a level drone has.
    """
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.arctan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def quaternion_rotate(q, v) -> np.ndarray:
    """Rotate vectors v (..., 3) by quaternions q (..., 4), (x, y, z, w) order, normalising q."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    u, w = q[..., :3], q[..., 3:]
    v = np.asarray(v, dtype=np.float64)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def relative_pose(head_position, head_yaw, drone_position, drone_yaw) -> np.ndarray:
    """Head pose (..., 4) = (x, y, z, theta) in the drone's yaw frame from world positions and yaws."""
    d = np.asarray(head_position, dtype=np.float64) - np.asarray(drone_position, dtype=np.float64)
    xy = world_to_yaw(d[..., :2], drone_yaw)
    theta = wrap_angle(np.asarray(head_yaw) - np.asarray(drone_yaw) - np.pi)
    return np.concatenate([xy, d[..., 2:3], np.asarray(theta)[..., None]], axis=-1)


def match_nearest(times: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each query time, the index of the nearest of the sorted `times` and |gap| (same unit)."""
    times = np.asarray(times)
    query = np.asarray(query)
    if len(times) == 0:
        return np.zeros(len(query), dtype=np.int64), np.full(len(query), np.inf)
    right = np.clip(np.searchsorted(times, query, side="left"), 0, len(times) - 1)
    left = np.clip(right - 1, 0, len(times) - 1)
    use_left = np.abs(query - times[left]) <= np.abs(times[right] - query)
    index = np.where(use_left, left, right)
    return index, np.abs(times[index] - query).astype(np.float64)


def match_held(times: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each query time, the latest of the sorted `times` at or before it, and its age; inf if none."""
    times = np.asarray(times)
    query = np.asarray(query)
    if len(times) == 0:
        return np.zeros(len(query), dtype=np.int64), np.full(len(query), np.inf)
    index = np.searchsorted(times, query, side="right") - 1
    valid = index >= 0
    index = np.maximum(index, 0)
    gap = np.where(valid, (query - times[index]).astype(np.float64), np.inf)
    return index, gap


# ---------------------------------------------------------------------------------------------------
# Reading one bag


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC)


@dataclass
class _Stream:
    """Record times (ns) and values of one topic, in record order."""

    t: list[int] = field(default_factory=list)
    rows: list = field(default_factory=list)
    header_frame: str | None = None
    child_frame: str | None = None
    corrupt: set[int] = field(default_factory=set)  # rows (images) that did not decode


def _open(path: Path):
    """An open rosbags Reader on `path`, or BagError naming the file."""
    from rosbags.rosbag1 import Reader

    try:
        reader = Reader(path)
        reader.open()
    except FileNotFoundError:
        raise BagError(f"{path}: no such file") from None
    except Exception as exc:  # noqa: BLE001 - rosbags raises ReaderError, OSError, struct errors ...
        raise BagError(f"{path}: not a readable ROS 1 bag: {_why(exc)}") from None
    return reader


def _check_topics(path: Path, reader) -> tuple[list, dict[str, str], int]:
    """The connections of the five topics, topic -> role, and their message count; BagError naming a missing one."""
    topics = reader.topics
    connections = []
    role_of: dict[str, str] = {}
    for role, (topic, msgtype) in TOPICS.items():
        info = topics.get(topic)
        if info is None or info.msgcount == 0:
            raise BagError(f"{path}: missing topic {topic} ({msgtype.replace('/msg/', '/')})")
        if info.msgtype != msgtype:
            raise BagError(f"{path}: topic {topic} has type {info.msgtype}, expected {msgtype}")
        connections.extend(info.connections)
        role_of[topic] = role
    return connections, role_of, sum(topics[t].msgcount for t, _ in TOPICS.values())


def _close(reader) -> None:
    try:
        reader.close()
    except Exception:  # noqa: BLE001
        pass


def check_bag(path: str | Path) -> int:
    """Open a bag and check that it holds the five topics (reads only its index). Returns its message count."""
    path = Path(path)
    reader = _open(path)
    try:
        return _check_topics(path, reader)[2]
    except BagError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise BagError(f"{path}: cannot read bag index (damaged?): {_why(exc)}") from None
    finally:
        _close(reader)


def _read(path: Path, options: ImportOptions, progress: bool) -> dict[str, _Stream]:
    """Read the five topics of one bag. Images are decoded and resized as they stream by."""
    typestore = _typestore()
    reader = _open(path)
    try:
        connections, role_of, total = _check_topics(path, reader)
        streams = {role: _Stream() for role in TOPICS}
        messages = reader.messages(connections=connections)
        if progress:
            from tqdm import tqdm

            messages = tqdm(messages, total=total, desc=path.name, unit="msg", leave=False)
        for connection, t_ns, raw in messages:
            role = role_of[connection.topic]
            msg = typestore.deserialize_ros1(raw, connection.msgtype)
            s = streams[role]
            s.t.append(t_ns)
            if role == "image":
                frame = _decode(msg.data)
                if frame is None:
                    s.corrupt.add(len(s.rows))
                    frame = np.zeros(IMAGE_SHAPE, dtype=np.uint8)
                s.rows.append(frame)
            elif role in ("head", "drone"):
                p, q = msg.pose.position, msg.pose.orientation
                s.rows.append((p.x, p.y, p.z, q.x, q.y, q.z, q.w))
            elif role == "mocap":
                p, q, v = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist.linear
                s.rows.append((p.x, p.y, p.z, q.x, q.y, q.z, q.w, v.x, v.y, v.z))
                if s.header_frame is None:
                    s.header_frame, s.child_frame = msg.header.frame_id, msg.child_frame_id
            else:  # odom
                v = msg.twist.twist.linear
                s.rows.append((v.x, v.y))
                if s.header_frame is None:
                    s.header_frame, s.child_frame = msg.header.frame_id, msg.child_frame_id
    except BagError:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged chunk or message can fail in many ways
        raise BagError(f"{path}: cannot read bag (damaged?): {_why(exc)}") from None
    finally:
        _close(reader)
    return streams


def _why(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


def _decode(data) -> np.ndarray | None:
    """JPEG bytes -> (60, 108, 3) RGB uint8 with the project's single resize, or None if undecodable."""
    buf = np.frombuffer(memoryview(data), dtype=np.uint8)
    if buf.size == 0:
        return None
    frame = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if frame is None:
        return None
    return preprocess(frame, color="bgr")


def _sorted(stream: _Stream) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(stream.t, dtype=np.int64)
    rows = np.asarray(stream.rows, dtype=np.float64)
    order = np.argsort(t, kind="stable")
    return t[order], rows[order]


def _twist_frame(options: ImportOptions, stream: _Stream) -> str:
    if options.mocap_twist_frame != "auto":
        return options.mocap_twist_frame
    child = (stream.child_frame or "").strip("/")
    header = (stream.header_frame or "").strip("/")
    return "world" if child in ("", header) else "body"


def session_name(path: Path) -> str:
    """HDF5 group name for a bag: its file name without .bag ('/' is not allowed in a group name)."""
    name = path.name[:-4] if path.name.endswith(".bag") else path.name
    return name.replace("/", "_") or "session"


_NUMBER_KEYWORD = re.compile(r"(?:session|sess|user|subject|s|u)[_\-\s]?0*(\d+)(?!\d)", re.IGNORECASE)


def session_number(name: str) -> int | None:
    """The session number a bag name carries: 'session_03' -> 3, '15' -> 15, 'user4' -> 4.

    A keyword (session, sess, user, subject, s, u) before the digits wins; otherwise the name must
    hold a single run of digits. Names such as dates ('2018-05-03-14-22') carry no number.
    """
    matches = _NUMBER_KEYWORD.findall(name)
    if len(matches) == 1:
        return int(matches[0])
    if matches:
        return None
    runs = re.findall(r"\d+", name)
    return int(runs[0]) if len(runs) == 1 else None


def _match_to_images(streams: dict, t_img: np.ndarray, order: np.ndarray, options: ImportOptions):
    """Each other stream's row for every image, by time: (keep, dropped, max_gap, matched). An image is
    kept while it decoded and every stream has a row within its allowed gap; dropped counts each
    reason once per image (the first that applies), max_gap is per topic in seconds."""
    keep = np.ones(len(t_img), dtype=bool)
    dropped: dict[str, int] = {}
    max_gap: dict[str, np.ndarray] = {}
    matched: dict[str, np.ndarray] = {}

    corrupt = streams["image"].corrupt
    bad_image = np.array([int(i) in corrupt for i in order], dtype=bool)
    dropped["corrupt_image"] = int(bad_image.sum())
    keep &= ~bad_image

    for role in ("head", "drone", "mocap", "odom"):
        t, rows = _sorted(streams[role])
        topic = TOPICS[role][0]
        if role == "odom" and options.odom_match == "held":
            index, gap_ns = match_held(t, t_img)
        else:
            index, gap_ns = match_nearest(t, t_img)
        gap = gap_ns / 1e9
        limit = options.max_odom_gap if role == "odom" else options.max_gap
        far = gap > limit
        dropped[topic] = int((far & keep).sum())
        keep &= ~far
        matched[role] = rows[index]
        max_gap[topic] = gap
    return keep, dropped, max_gap, matched


def read_bag(path: str | Path, options: ImportOptions = ImportOptions(), *, progress: bool = False,
             name: str | None = None) -> tuple[Session, BagSummary]:
    """Convert one bag into one Session (in memory) and a summary of what was dropped."""
    path = Path(path)
    name = name or session_name(path)
    streams = _read(path, options, progress)

    t_img = np.asarray(streams["image"].t, dtype=np.int64)
    images = streams["image"].rows
    order = np.argsort(t_img, kind="stable")
    t_img = t_img[order]
    n = len(t_img)
    t0 = int(t_img[0])

    keep, dropped, max_gap, matched = _match_to_images(streams, t_img, order, options)
    head, drone, mocap, odom = (matched[r] for r in ("head", "drone", "mocap", "odom"))
    yaw_drone = quaternion_yaw(drone[:, 3:7])
    yaw_head = quaternion_yaw(head[:, 3:7]) + options.head_yaw_offset
    pose = relative_pose(head[:, :3], yaw_head, drone[:, :3], yaw_drone)

    frame = _twist_frame(options, streams["mocap"])
    v_world = mocap[:, 7:10]
    if frame == "body":
        with np.errstate(invalid="ignore", divide="ignore"):  # zero quaternions -> NaN -> dropped below
            v_world = quaternion_rotate(mocap[:, 3:7], v_world)
    velocity = world_to_yaw(v_world[:, :2], yaw_drone)
    odom_xy = odom[:, :2]

    finite = np.isfinite(pose).all(axis=1) & np.isfinite(velocity).all(axis=1) & np.isfinite(odom_xy).all(axis=1)
    for q in (head[:, 3:7], drone[:, 3:7]):  # a zero quaternion is no orientation (e.g. tracking lost)
        finite &= np.linalg.norm(q, axis=1) > 1e-6
    dropped["invalid"] = int((~finite & keep).sum())
    keep &= finite

    kept = np.flatnonzero(keep)
    if len(kept) == 0:
        raise BagError(
            f"{path}: no frame has every topic within the allowed gap "
            f"(dropped: {', '.join(f'{k} {v}' for k, v in dropped.items() if v)})"
        )
    pose, velocity, odom_xy = pose[kept], velocity[kept], odom_xy[kept]
    labels = control(pose, velocity)
    image = np.stack([images[order[i]] for i in kept]).astype(np.uint8, copy=False)
    t = (t_img[kept] - t0) / 1e9
    gaps = {topic: float(g[kept].max()) for topic, g in max_gap.items()}

    summary = BagSummary(name=name, path=path, frames_total=n, frames_kept=len(kept), dropped=dropped, max_gap=gaps)
    attrs = {
        "source_bag": path.name,
        "source": "ros bag (Mantegazza et al. 2019 recordings)",
        "generator": "follower.learn.bags",
        "generator_version": IMPORTER_VERSION,
        "frames_total": n,
        "frames_kept": len(kept),
        "frames_dropped": n - len(kept),
        "dropped": dropped,
        "max_gap_s": gaps,
        "message_counts": {TOPICS[r][0]: len(s.t) for r, s in streams.items()},
        "record_start_ns": t0,
        "mocap_twist_frame": frame,
        "mocap_frame_ids": [streams["mocap"].header_frame or "", streams["mocap"].child_frame or ""],
        "odom_frame_ids": [streams["odom"].header_frame or "", streams["odom"].child_frame or ""],
        "odom_match": options.odom_match,
        "head_yaw_offset": float(options.head_yaw_offset),
        "resize": RESIZE,
    }
    number = session_number(name)
    if number is not None:
        attrs["session_number"] = number
    session = Session(
        name=name,
        image=image,
        pose=pose.astype(np.float32),
        odom=odom_xy.astype(np.float32),
        velocity=velocity.astype(np.float32),
        control=labels.astype(np.float32),
        t=t.astype(np.float64),
        attrs=attrs,
    )
    return session, summary


# ---------------------------------------------------------------------------------------------------
# Importing a directory


def find_bags(source: str | Path) -> list[Path]:
    """The bags to import: `source` itself if it is a file, else the *.bag files in it (sorted)."""
    source = Path(source)
    if source.is_file():
        return [source]
    if not source.exists():
        raise BagError(f"{source}: no such file or directory")
    bags = sorted(p for p in source.iterdir() if p.suffix == ".bag" and p.is_file())
    if not bags:
        raise BagError(f"{source}: holds no .bag files")
    return bags


def _check_writable(out: Path) -> None:
    if out.is_dir():
        raise BagError(f"{out}: cannot write: is a directory")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise BagError(f"{out}: cannot write: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise BagError(f"{out}: cannot write: permission denied")


def _resolve_test(names: Sequence[str], test_sessions: Iterable[int | str] | None) -> tuple[list[str], list[str]]:
    """Test session names from numbers or names; None means the paper's 3, 4, 6, 15 if the names carry them."""
    numbers = {n: session_number(n) for n in names}
    if test_sessions is None:
        wanted: list[int | str] = list(PAPER_TEST_SESSIONS)
        known = [v for v in numbers.values() if v is not None]
        if len(known) != len(names) or len(set(known)) != len(known):
            return [], []  # names do not carry unique numbers: no default split
        strict = False
    else:
        wanted = list(test_sessions)
        strict = True
    chosen, missing = [], []
    for w in wanted:
        if isinstance(w, str) and w in names:
            hits = [w]
        else:
            try:
                k = int(w)
            except (TypeError, ValueError):
                hits = []
            else:
                hits = [n for n, v in numbers.items() if v == k]
        if len(hits) == 1:
            chosen.append(hits[0])
        elif strict:
            missing.append(str(w))
    return sorted(set(chosen)), missing


def import_bags(
    source: str | Path,
    out: str | Path,
    *,
    test_sessions: Iterable[int | str] | None = None,
    options: ImportOptions = ImportOptions(),
    progress: bool = False,
    on_session: Callable[[BagSummary], None] | None = None,
) -> ImportReport:
    """Import every bag of `source` (a directory or one bag) into the dataset file `out`, atomically.

    test_sessions: session numbers (as the bag names carry them) or session names; None uses the
    paper's 3, 4, 6, 15 when the bag names carry unique numbers, and no test split otherwise.
    Raises BagError (naming the file, and the topic where it applies) or DatasetError.
    """
    out = Path(out)
    bags = find_bags(source)
    _check_writable(out)
    names = [session_name(b) for b in bags]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise BagError(f"{source}: bags with the same name: {', '.join(dup)}")
    test, missing = _resolve_test(names, None if test_sessions is None else list(test_sessions))
    for bag in bags:  # fail before hours of decoding, not after
        check_bag(bag)
    summaries: list[BagSummary] = []

    def sessions() -> Iterator[Session]:
        for bag, name in zip(bags, names):
            session, summary = read_bag(bag, options, progress=progress, name=name)
            summaries.append(summary)
            if on_session is not None:
                on_session(summary)
            yield session

    attrs = {
        "generator": "follower data import-bags",
        "generator_version": IMPORTER_VERSION,
        "source": "ros bags",
        "test_sessions": json.dumps(test),
        "resize": RESIZE,
        "importer_options": {
            "max_gap": options.max_gap,
            "max_odom_gap": options.max_odom_gap,
            "odom_match": options.odom_match,
            "mocap_twist_frame": options.mocap_twist_frame,
            "head_yaw_offset": options.head_yaw_offset,
        },
        "topics": {role: topic for role, (topic, _) in TOPICS.items()},
    }
    try:
        write_dataset(out, sessions(), attrs)
    except DatasetError as exc:
        raise BagError(str(exc)) from None
    return ImportReport(out=out, sessions=summaries, test_sessions=test, missing_test=missing)
