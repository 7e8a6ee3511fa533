"""The daemon's configuration: pydantic models loaded from a TOML file (see configs/).

Every model forbids unknown keys, and every number has a finite range, so a typo or a bad value is
refused at start with one line that names the key, rather than flying with a default the operator did
not mean. Values are strict: a number is not read from a string, a boolean is not a number (nor a
number a boolean), a float is not an integer (an integer is accepted where a float is asked), and
NaN and infinity are refused everywhere. The ranges are listed in docs/operations.md, generated from
these models by `ranges_markdown()` (tests/test_hardening_config.py keeps the two in step).
"""

from __future__ import annotations

import ipaddress
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Union, get_args, get_origin
from urllib.parse import urlparse

from annotated_types import Ge, Gt, Le, Lt
from pydantic import BaseModel, ConfigDict, Discriminator, Field, Strict, Tag, ValidationError, field_validator, model_validator
from pydantic.fields import FieldInfo

from follower.core.controller import ControllerParams
from follower.core.fence import Fence
from follower.core.motion import RATE_HZ
from follower.core.types import IMAGE_SHAPE
from follower.policy import WARMUP_TIMEOUT_S
from follower.shipped import POLICIES
from follower.tomlfile import read_toml


_HOST_PORT = r"^[^:\s]+:\d{1,5}$"
MAX_PORT = 65535


def _check_port(text: str) -> None:
    """A port at the end of HOST:PORT (or scheme://HOST:PORT) must be 1..65535. Other malformed
    addresses are left to the adapter that parses them (it names what is wrong at start)."""
    port = text.rpartition(":")[2].partition("/")[0]
    if port.isascii() and port.isdigit() and not 0 < int(port) <= MAX_PORT:
        raise ValueError(f"the port must be between 1 and {MAX_PORT}")


class ConfigError(Exception):
    """A configuration file that cannot be used; str() is one line naming the file, key and value."""


# strict: no "30" -> 30.0, no True -> 1; allow_inf_nan=False: NaN and +-inf are refused on every float.
STRICT = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

# Paths are read from TOML strings, so they are the one type that converts.
LaxPath = Annotated[Path, Strict(False)]


class _Model(BaseModel):
    model_config = STRICT


class DaemonSection(_Model):
    # At least 1 Hz: a slower tick stalls the daemon (and SIGTERM waits for the next tick).
    rate_hz: float = Field(RATE_HZ, ge=1.0, le=200.0, description="tick rate")
    inference_deadline_ms: float = Field(25.0, ge=1.0, le=1000.0, description="a later policy output gives hover")


class SupervisorSection(_Model):
    frame_max_age_ms: float = Field(150.0, gt=0.0, le=5000.0)
    odometry_max_age_ms: float = Field(500.0, gt=0.0, le=5000.0)
    holdoff_ms: float = Field(500.0, ge=0.0, le=60000.0, description="a fault must stay gone this long")
    black_frame_level: float = Field(8.0, ge=0.0, le=255.0, description="mean pixel value below which a frame is black")


class SimVideo(_Model):
    kind: Literal["sim"] = "sim"


class StreamVideo(_Model):
    """A network camera (follower.video.stream): RTSP, or RTP described by an SDP file (the Bebop 2)."""

    kind: Literal["rtsp", "sdp"]
    url: str = Field(min_length=1, description="rtsp://host/path or the path of an SDP file")
    # GStreamer hands each picture to the decoder at its last packet; FFmpeg's parser a frame period
    # later (bench/video_latency.py --decoder). GStreamer needs Debian's python3-gi and its plugins:
    # "auto" takes it where they are installed, else FFmpeg (OpenCV's, always there).
    decoder: Literal["auto", "gstreamer", "ffmpeg"] = Field(
        "auto", description="who decodes the H.264 stream (auto: GStreamer where installed, else FFmpeg)")
    open_timeout_ms: int = Field(3000, gt=0, le=60000)
    read_timeout_ms: int = Field(500, gt=0, le=60000, description="a frozen stream is noticed after 2-3x this")
    # On loopback at 30 fps about one frame period plus a few ms with FFmpeg, a few ms with GStreamer
    # (bench/video_latency.py), plus a real camera's own pipeline; too high is the safe side: frames
    # then look older than they are.
    latency_ms: float = Field(40.0, ge=0.0, le=2000.0, description="glass to decoded of the fastest frames")
    lost_after_ms: float = Field(500.0, gt=0.0, le=60000.0, description="no frame for this long: the video is lost")
    reconnect_min_ms: float = Field(100.0, gt=0.0, le=60000.0, description="first wait before reopening")
    reconnect_max_ms: float = Field(5000.0, gt=0.0, le=60000.0, description="the doubling wait stops here")
    # Only for a camera on this host that paints its render time below the picture (the simulated
    # vehicles' `--timecode`): the strip is cropped and the time read (follower/video/timecode.py).
    timecode: bool = Field(False, description="frames carry their render time in a strip below the picture")
    # A smaller picture would be stretched into the policy's 108x60 (2x2, 2048x16): not a view to fly on.
    min_width: int = Field(IMAGE_SHAPE[1], ge=1, le=8192, description="a narrower picture is a frame fault")
    min_height: int = Field(IMAGE_SHAPE[0], ge=1, le=8192, description="a lower picture is a frame fault")

    @model_validator(mode="after")
    def _url_fits_kind(self) -> "StreamVideo":
        if self.kind == "rtsp" and urlparse(self.url).scheme not in ("rtsp", "rtsps"):
            raise ValueError(f"video.url = {self.url!r}: kind 'rtsp' needs an rtsp:// URL")
        if self.kind == "sdp" and "://" in self.url:
            raise ValueError(f"video.url = {self.url!r}: kind 'sdp' needs the path of an SDP file")
        if self.reconnect_min_ms > self.reconnect_max_ms:
            raise ValueError(f"video.reconnect_min_ms = {self.reconnect_min_ms} exceeds reconnect_max_ms")
        return self


class SimLink(_Model):
    kind: Literal["sim"] = "sim"


class MavlinkLink(_Model):
    """follower.links.mavlink: ArduPilot Copter (GUIDED_NOGPS attitude targets) or PX4 (OFFBOARD velocity)."""

    kind: Literal["mavlink"]
    address: str = Field("udpin:127.0.0.1:14550", min_length=1, description="udpin:/udpout:/tcp:HOST:PORT or a serial device")
    autopilot: Literal["ardupilot", "px4"] = "ardupilot"
    system_id: int = Field(255, ge=1, le=255, description="our MAVLink system id")
    # The vehicle is configured, never learnt from whoever speaks first (a router in between is too).
    vehicle_system_id: int = Field(1, ge=1, le=255, description="the vehicle's MAVLink system id (SYSID_THISMAV, MAV_SYS_ID)")
    vehicle_component_id: int = Field(1, ge=1, le=255, description="its autopilot's component id")
    signing_key: LaxPath | None = Field(None, description="MAVLink 2 signing key file (64 hex digits, mode 0600): "
                                        "sign what we send, drop what is not signed with it")
    max_velocity_mps: float = Field(3.0, gt=0.0, le=10.0, description="PX4: largest horizontal speed of a velocity setpoint sent")
    odometry_max_speed_mps: float = Field(10.0, gt=0.0, le=40.0, description="odometry faster than this is implausible: a fault")
    odometry_max_accel_mps2: float = Field(20.0, gt=0.0, le=100.0, json_schema_extra={"unit": "m/s^2"},
                                          description="odometry whose velocity changes faster is implausible")
    odometry_max_jump_m: float = Field(1.0, gt=0.0, le=20.0, description="odometry whose position jumps further is implausible")
    deadman_ms: float = Field(500.0, gt=0.0, le=3000.0, description="the vehicle's own timeout is longer")
    heartbeat_timeout_s: float = Field(1.5, ge=0.5, le=10.0, description="no HEARTBEAT this long: link lost")
    telemetry_hz: float = Field(30.0, ge=1.0, le=100.0, description="ATTITUDE and LOCAL_POSITION_NED rate asked for")
    max_tilt_deg: float = Field(20.0, gt=0.0, le=45.0, description="ArduPilot: largest roll or pitch commanded")
    yaw_lead_deg: float = Field(30.0, gt=0.0, le=90.0, description="ArduPilot: furthest the yaw target leads the yaw")
    velocity_lead_mps: float = Field(0.5, gt=0.0, le=3.0,
                                     description="PX4: furthest the velocity reference leads the measured velocity")
    link_loss_landing_ok: bool = Field(False, description="accept a vehicle whose link-loss failsafe lands (PX4 "
                                       "COM_OBL_RC_ACT = 4, ArduPilot FS_GCS_ENABLE = 5 or 7) instead of holding")
    takeoff_altitude_m: float = Field(1.2, ge=0.3, le=10.0, description="height above the ground to take off to")
    takeoff_climb_mps: float = Field(0.5, gt=0.0, le=2.5,
                                     description="ArduPilot: climb rate of the takeoff (at most its WPNAV_SPEED_UP)")

    @field_validator("address")
    @classmethod
    def _address_port(cls, address: str) -> str:
        if address.startswith(("udpin:", "udpout:", "udp:", "tcp:", "tcpin:")):
            _check_port(address)
        return address

    @field_validator("signing_key")
    @classmethod
    def _readable_key(cls, path: Path | None) -> Path | None:
        if path is not None:
            from follower.links.mavlink.signing import read_key_file

            read_key_file(path)  # ValueError naming what is wrong with the file (its mode above all)
        return path

    @model_validator(mode="after")
    def _within_vehicle_limits(self) -> "MavlinkLink":
        if self.autopilot == "px4" and self.deadman_ms > 800.0:
            raise ValueError(
                f"link.deadman_ms = {self.deadman_ms:g}: PX4 leaves OFFBOARD after 1 s without setpoints; use at most 800"
            )
        return self


class BebopLink(_Model):
    """Parrot Bebop 2 over ARSDK3 (follower.links.bebop)."""

    kind: Literal["bebop"]
    host: str = Field("192.168.42.1", min_length=1)
    discovery_port: int = Field(44444, ge=1, le=65535)
    d2c_port: int = Field(43210, ge=1, le=65535, description="UDP port we receive the drone's data on")
    deadman_ms: float = Field(150.0, gt=0.0, le=1000.0, description="a movement PCMD, then nothing this long: send hover")
    handshake_timeout_ms: float = Field(3000.0, ge=100.0, le=60000.0)
    link_timeout_ms: float = Field(1000.0, ge=200.0, le=10000.0, description="no data this long: link lost (navdata is 5 Hz)")
    odometry_lag_ms: float = Field(50.0, ge=0.0, le=1000.0, description="the drone's velocity is this old when it arrives")
    stream_port: int = Field(55004, ge=1, le=65535, description="UDP port the drone streams H.264 RTP to")
    stream_control_port: int = Field(55005, ge=1, le=65535, description="its RTCP port")
    sdp_path: LaxPath | None = Field(None, description="write the SDP file of the video stream here on connect")
    pose_feed: str | None = Field(None, pattern=_HOST_PORT,
                                  description="HOST:PORT to receive an external pose (UDP JSON) instead of dead reckoning")
    pose_source: str | None = Field(None, pattern=r"^[^:\s]+(:\d{1,5})?$",
                                    description="HOST or HOST:PORT: the only sender the pose feed hears (default: its own host)")
    pose_max_age_ms: float = Field(300.0, gt=0.0, le=5000.0, description="an older external pose falls back to dead reckoning")
    action_timeout_ms: float = Field(3000.0, ge=200.0, le=30000.0,
                                     description="a take-off or landing the Bebop has not reported under way by then: failed")

    @field_validator("pose_feed", "pose_source")
    @classmethod
    def _pose_port(cls, address: str | None) -> str | None:
        if address is not None and ":" in address:
            _check_port(address)
        return address

    @model_validator(mode="after")
    def _pose_source_named(self) -> "BebopLink":
        if self.pose_feed is not None and self.pose_source is None and self.pose_feed.rsplit(":", 1)[0] in ("0.0.0.0", "*"):
            raise ValueError(f"link.pose_feed = {self.pose_feed!r} hears every address: set link.pose_source, the one sender to hear")
        return self


class PoliciesSection(_Model):
    dir: LaxPath = Field(POLICIES, description="folder of the policies (default: those installed with the package)")
    load: list[str] = Field(default_factory=lambda: ["a1", "a2", "a3"], min_length=1)
    active: str = "a1"
    # Per policy; the start (all of them, before READY=1) must fit systemd's TimeoutStartSec=60.
    warmup_timeout_s: float = Field(WARMUP_TIMEOUT_S, gt=0.0, le=60.0,
                                    description="a policy whose warm-up runs longer is refused at start")

    @model_validator(mode="after")
    def _active_is_loaded(self) -> "PoliciesSection":
        if self.active not in self.load:
            raise ValueError(f"policies.active={self.active!r} is not among policies.load={self.load}")
        return self


def _is_loopback_host(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name other than localhost may resolve to any interface


def _is_loopback(endpoint: str) -> bool:
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    return _is_loopback_host(urlparse(endpoint).hostname or "")


def _is_file_socket(endpoint: str) -> bool:
    """ipc://PATH (a socket file, whose permissions decide who connects) or inproc:// (this process only).
    ipc://@NAME is Linux's abstract namespace: no file, no permissions, any local user connects."""
    return endpoint.startswith("inproc://") or (endpoint.startswith("ipc://") and not endpoint.startswith("ipc://@"))


class ConsoleSection(_Model):
    # None: ipc://<runtime directory>/console.sock and status.sock (follower.daemon.console.runtime_dir),
    # sockets only the daemon's user and group can open.
    command: str | None = Field(None, description="REP socket for commands (default: ipc:// in the runtime directory)")
    status: str | None = Field(None, description="PUB socket streaming status at 10 Hz (default: ipc:// beside it)")
    curve_secret_key: LaxPath | None = Field(None, description="server key file from `follower console keys`")
    curve_authorized_keys: LaxPath | None = Field(None, description="folder of the clients' public keys")
    # TCP on loopback has no permissions: every local user (nobody included) could arm and fly.
    unauthenticated_loopback: bool = Field(
        False, description="allow tcp:// on loopback without CURVE keys: any local user can then command the daemon")

    @field_validator("command", "status")
    @classmethod
    def _endpoint_port(cls, endpoint: str | None) -> str | None:
        if endpoint is not None and endpoint.startswith(("tcp://", "udp://", "ws://", "wss://")):
            _check_port(endpoint)
        return endpoint

    @model_validator(mode="after")
    def _access_is_controlled(self) -> "ConsoleSection":
        endpoints = [e for e in (self.command, self.status) if e is not None]
        curve = self.curve_secret_key is not None and self.curve_authorized_keys is not None
        remote = [e for e in endpoints if not _is_loopback(e)]
        if remote and not curve:
            raise ValueError(
                f"console binds {remote[0]} beyond loopback: set console.curve_secret_key and "
                "console.curve_authorized_keys (generate them with `follower console keys`)"
            )
        open_locally = [e for e in endpoints if not _is_file_socket(e)]
        if open_locally and not curve and not self.unauthenticated_loopback:
            raise ValueError(
                f"console binds {open_locally[0]}, which every local user can reach: leave console.command and "
                "console.status unset (ipc:// sockets of the daemon's user and group), set CURVE keys, or opt in "
                "with console.unauthenticated_loopback = true"
            )
        return self


class LogSection(_Model):
    dir: LaxPath = Path("runs/flights")
    frames: bool = Field(True, description="record the 108x60 frames (JPEG) for replay")


class LiveSection(_Model):
    """The live view: a Foxglove WebSocket server with the flight log's channels (follower.daemon.live)."""

    enabled: bool = Field(False, description="stream the live view to Foxglove (or `follower run --live`)")
    # Loopback by default: the server has no authentication, and anyone who reaches it sees the camera.
    host: str = Field("127.0.0.1", min_length=1, max_length=253, pattern=r"^[A-Za-z0-9_.:-]+$",
                      description="address to bind (0.0.0.0: every interface, with beyond_loopback)")
    port: int = Field(8765, ge=1, le=MAX_PORT, description="TCP port of the WebSocket server")
    beyond_loopback: bool = Field(False, description="let host be off loopback: whoever reaches it sees the camera")

    @model_validator(mode="after")
    def _loopback_unless_asked(self) -> "LiveSection":
        if not self.beyond_loopback and not _is_loopback_host(self.host):
            raise ValueError(
                f"live.host = {self.host!r} is beyond loopback, and the live view has no authentication (anyone "
                "who reaches it sees the camera): bind 127.0.0.1 and tunnel (ssh -L), or set live.beyond_loopback = true"
            )
        return self


class _PluginSection(BaseModel):
    """A [video] or [link] of a kind a third-party package adds (entry points `follower.video`,
    `follower.links`): its other keys are that adapter's to check."""

    model_config = ConfigDict(extra="allow", frozen=True, strict=True, allow_inf_nan=False)
    kind: str

    @staticmethod
    def _known() -> dict[str, str]:  # pragma: no cover - overridden
        raise NotImplementedError

    @field_validator("kind")
    @classmethod
    def _installed(cls, kind: str) -> str:
        known = cls._known()
        if kind not in known:
            raise ValueError(f"must be one of {sorted(known)}")
        return kind


class PluginLink(_PluginSection):
    @staticmethod
    def _known() -> dict[str, str]:
        from follower.links import kinds

        return {"sim": "", **kinds()}


class PluginVideo(_PluginSection):
    @staticmethod
    def _known() -> dict[str, str]:
        from follower.video import kinds

        return {"sim": "", **kinds()}


def _kind(builtin: tuple[str, ...]):
    def tag(value) -> str:
        kind = value.get("kind", "sim") if isinstance(value, dict) else getattr(value, "kind", None)
        return kind if kind in builtin else "plugin"
    return Discriminator(tag)


Video = Annotated[
    Union[Annotated[SimVideo, Tag("sim")], Annotated[StreamVideo, Tag("rtsp")], Annotated[StreamVideo, Tag("sdp")],
          Annotated[PluginVideo, Tag("plugin")]],
    _kind(("sim", "rtsp", "sdp")),
]
Link = Annotated[
    Union[Annotated[SimLink, Tag("sim")], Annotated[MavlinkLink, Tag("mavlink")], Annotated[BebopLink, Tag("bebop")],
          Annotated[PluginLink, Tag("plugin")]],
    _kind(("sim", "mavlink", "bebop")),
]


class Config(_Model):
    daemon: DaemonSection = DaemonSection()
    video: Video = SimVideo()
    link: Link = SimLink()
    policies: PoliciesSection = PoliciesSection()
    # None: each A1 policy flies with its manifest's parameters, as offline evaluation does.
    controller: ControllerParams | None = None
    fence: Fence = Fence()
    supervisor: SupervisorSection = SupervisorSection()
    console: ConsoleSection = ConsoleSection()
    log: LogSection = LogSection()
    live: LiveSection = LiveSection()


_TAGGED = ("video", "link")  # discriminated unions: pydantic puts the tag in the error's location
_TAG_MODELS = {"video": {"sim": SimVideo, "rtsp": StreamVideo, "sdp": StreamVideo},
               "link": {"sim": SimLink, "mavlink": MavlinkLink, "bebop": BebopLink}}
_SECTIONS = {"daemon": DaemonSection, "policies": PoliciesSection, "controller": ControllerParams, "fence": Fence,
             "supervisor": SupervisorSection, "console": ConsoleSection, "log": LogSection,
             "live": LiveSection}
_UNIT_SUFFIXES = (("_ms", "ms"), ("_hz", "Hz"), ("_deg", "deg"), ("_mps", "m/s"), ("_s", "s"), ("_m", "m"))
_NUMBER_ERRORS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal", "finite_number", "float_type",
                  "float_parsing", "int_type", "int_parsing", "int_from_float", "bool_type", "bool_parsing"}


# -- ranges: one home for what every number may be (the error messages and docs/operations.md) ------


@dataclass(frozen=True)
class Range:
    """The allowed values of one numeric config key; every bound is finite."""

    kind: str  # "float", "int" or "bool"
    low: float | None = None
    low_open: bool = False  # gt rather than ge
    high: float | None = None
    high_open: bool = False
    unit: str = ""

    def interval(self) -> str:
        if self.kind == "bool":
            return "true or false"
        lo = f"{'>' if self.low_open else '>='} {self.low:g}" if self.low is not None else ""
        hi = f"{'<' if self.high_open else '<='} {self.high:g}" if self.high is not None else ""
        return ", ".join(x for x in (lo, hi) if x)

    def sentence(self) -> str:
        """'must be a number between 0.3 and 10 m' and the like."""
        if self.kind == "bool":
            return "must be true or false"
        what = "an integer" if self.kind == "int" else "a number"
        unit = f" {self.unit}" if self.unit else ""
        if self.low is not None and self.high is not None and not self.low_open and not self.high_open:
            return f"must be {what} between {self.low:g} and {self.high:g}{unit}"
        parts = []
        if self.low is not None:
            parts.append(f"{'greater than' if self.low_open else 'at least'} {self.low:g}")
        if self.high is not None:
            parts.append(f"{'less than' if self.high_open else 'at most'} {self.high:g}")
        return f"must be {what} {' and '.join(parts)}{unit}"

    def contains(self, value) -> bool:
        if self.kind == "bool":
            return isinstance(value, bool)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return False
        if self.kind == "int" and not isinstance(value, int):
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        if self.high is not None and (value >= self.high if self.high_open else value > self.high):
            return False
        return True


def _unit(name: str, field: FieldInfo) -> str:
    extra = field.json_schema_extra if isinstance(field.json_schema_extra, dict) else {}
    if "unit" in extra:
        return str(extra["unit"])
    return next((unit for suffix, unit in _UNIT_SUFFIXES if name.endswith(suffix)), "")


def _bounds(kind: str, metadata, unit: str) -> Range:
    low = high = None
    low_open = high_open = False
    for m in metadata:
        if isinstance(m, Ge):
            low = m.ge
        elif isinstance(m, Gt):
            low, low_open = m.gt, True
        elif isinstance(m, Le):
            high = m.le
        elif isinstance(m, Lt):
            high, high_open = m.lt, True
    return Range(kind, low, low_open, high, high_open, unit)


def field_range(name: str, field: FieldInfo) -> Range | None:
    """The Range of a numeric or boolean field (for a (low, high) pair: of each number), else None."""
    annotation = field.annotation
    args = [a for a in get_args(annotation) if a is not type(None)]
    if get_origin(annotation) is Union and len(args) == 1:  # Optional[X]
        annotation = args[0]
    if annotation is bool:
        return Range("bool")
    if annotation in (int, float):
        return _bounds(annotation.__name__, field.metadata, _unit(name, field))
    if get_origin(annotation) is tuple:
        items = get_args(annotation)
        if items and all(get_origin(i) is Annotated and get_args(i)[0] is float for i in items):
            inner = get_args(items[0])[1:]
            metadata = [m for info in inner if isinstance(info, FieldInfo) for m in info.metadata]
            return _bounds("float", metadata, _unit(name, field))
    return None


def _models_in(annotation) -> list[type[BaseModel]]:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    found: list[type[BaseModel]] = []
    for arg in get_args(annotation):
        for m in _models_in(arg):
            if m not in found:
                found.append(m)
    return found


def section_models() -> list[tuple[str, type[BaseModel]]]:
    """(section, model) for every built-in model a config file can hold, found by walking Config."""
    out = []
    for section, field in Config.model_fields.items():
        for model in _models_in(field.annotation):
            if not issubclass(model, _PluginSection):
                out.append((section, model))
    return out


def config_ranges() -> list[tuple[str, type[BaseModel], str, Range, object, str]]:
    """(section, model, key, Range, default, description) for every number and boolean in the config."""
    rows = []
    for section, model in section_models():
        for key, field in model.model_fields.items():
            r = field_range(key, field)
            if r is not None:
                rows.append((section, model, key, r, field.get_default(call_default_factory=True), field.description or ""))
    return rows


def ranges_markdown() -> str:
    """The table of docs/operations.md, "Ranges" (regenerate it with this function after a change)."""
    lines = ["| key | kind | allowed | unit | default | meaning |", "|---|---|---|---|---|---|"]
    for section, model, key, r, default, description in config_ranges():
        kinds = [k for k, m in _TAG_MODELS.get(section, {}).items() if m is model]
        where = f"{section}.{key}" + (f" ({' / '.join(kinds)})" if kinds else "")
        if isinstance(default, tuple):
            default = "[" + ", ".join(f"{v:g}" for v in default) + "]"
        elif isinstance(default, bool):
            default = str(default).lower()
        elif isinstance(default, float):
            default = f"{default:g}"
        kind = r.kind + (" pair" if isinstance(model.model_fields[key].get_default(), tuple) else "")
        lines.append(f"| `{where}` | {kind} | {r.interval()} | {r.unit} | {default} | {description} |")
    return "\n".join(lines) + "\n"


def _field_at(loc: list[str], tag: str | None) -> tuple[str, FieldInfo] | None:
    """The model field an error location points at (loc without the union tag)."""
    if not loc:
        return None
    model = _TAG_MODELS.get(loc[0], {}).get(tag or "") if loc[0] in _TAGGED else _SECTIONS.get(loc[0])
    if model is None or len(loc) < 2 or loc[1] not in model.model_fields:
        return None
    return loc[1], model.model_fields[loc[1]]


def describe_error(error: dict, prefix: tuple[str, ...] = ()) -> str:
    """One readable line for one pydantic error of the config (or of a section under `prefix`)."""
    loc = [*prefix, *(str(part) for part in error["loc"])]
    tag = None
    if len(loc) > 2 and loc[0] in _TAGGED:
        tag = loc.pop(1)
    key = ".".join(loc)
    message = error["msg"].removeprefix("Value error, ")
    value = error.get("input")
    if error["type"] == "extra_forbidden":
        return f"unknown key {key!r} (= {_shown(value)})"
    if error["type"] == "missing":
        return f"missing key {key!r}"
    if error["type"] == "union_tag_invalid":
        return f"{key}.kind = {value.get('kind')!r}: must be one of {error['ctx']['expected_tags']}"
    if error["type"] in _NUMBER_ERRORS:
        found = _field_at(loc, tag)
        r = field_range(*found) if found else None
        if r is not None:
            return f"{key} = {_shown(value)}: {r.sentence()}"
    if isinstance(value, dict) and error["type"] == "value_error":
        return message  # a check across keys: its message names them
    return f"{key} = {_shown(value)}: {message}"


def _shown(value) -> str:
    try:
        text = repr(value)
    except (RecursionError, ValueError):  # nested past the recursion limit; an int of over 4300 digits
        return f"<a {type(value).__name__} too deep or too long to show>"
    return text if len(text) <= 80 else text[:77] + "..."


_describe = describe_error


def parse_config(data: dict, source: str = "<config>") -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        try:
            errors = exc.errors()
            message = _describe(errors[0])
        except (RecursionError, ValueError):  # a value nested past the recursion limit, or an int too long
            raise ConfigError(f"{source}: a value nested too deep or too long to check") from None
        more = len(errors) - 1
        tail = f" (and {more} more)" if more else ""
        raise ConfigError(f"{source}: {message}{tail}") from None
    except (RecursionError, ValueError, OverflowError) as exc:  # in the models' own checks: never a traceback
        raise ConfigError(f"{source}: cannot be checked ({type(exc).__name__}: {str(exc)[:120]})") from None


def load_config(path: str | Path) -> Config:
    """Load and validate a TOML configuration; raises ConfigError with one readable line. Relative
    paths in it are relative to the file's folder (resolve_paths)."""
    return parse_config(resolve_paths(read_toml(path, ConfigError), Path(path).parent), str(path))


# -- paths and where the config is -------------------------------------------------------------------

# The keys that name a file or folder ([video] url too, for kind "sdp").
PATH_KEYS = (("policies", "dir"), ("log", "dir"), ("console", "curve_secret_key"),
             ("console", "curve_authorized_keys"), ("link", "sdp_path"), ("link", "signing_key"))


def resolve_paths(data: dict, base: Path) -> dict:
    """`data` with each relative path in it joined to `base`: a config means the same files whatever
    folder the daemon starts in (systemd's is /var/lib/follower). Keys left out keep their defaults:
    the installed policies, and runs/flights in the working folder. Values of the wrong type are left
    for the validation to name."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    keys = list(PATH_KEYS)
    video = out.get("video")
    if isinstance(video, dict) and video.get("kind") == "sdp" and "://" not in str(video.get("url", "://")):
        keys.append(("video", "url"))
    for section, key in keys:
        table = out.get(section)
        if isinstance(table, dict) and isinstance(table.get(key), str) and table[key]:
            path = Path(table[key]).expanduser()
            table[key] = str(path if path.is_absolute() else base / path)
    return out


CONFIG_NAME = "follower.toml"
SYSTEM_CONFIG_DIR = Path("/etc/follower")


def config_search_path(environ=None, system_dir: Path = SYSTEM_CONFIG_DIR) -> list[Path]:
    """Where a command looks for the config when --config is not given, in order:
    $XDG_CONFIG_HOME/follower/follower.toml (~/.config when unset; the XDG spec ignores a relative
    one), then /etc/follower/follower.toml."""
    environ = os.environ if environ is None else environ
    xdg = environ.get("XDG_CONFIG_HOME", "")
    if not os.path.isabs(xdg):
        home = environ.get("HOME", "")
        xdg = os.path.join(home, ".config") if os.path.isabs(home) else ""
    user = [Path(xdg) / "follower" / CONFIG_NAME] if xdg else []
    return [*user, system_dir / CONFIG_NAME]


def find_config(explicit: str | Path | None = None, environ=None, system_dir: Path = SYSTEM_CONFIG_DIR) -> Path | None:
    """--config if given, else the first file of config_search_path() that exists, else None."""
    if explicit is not None:
        return Path(explicit)
    return next((p for p in config_search_path(environ, system_dir) if p.exists()), None)


def no_config_message(environ=None, system_dir: Path = SYSTEM_CONFIG_DIR) -> str:
    places = " or ".join(str(p) for p in config_search_path(environ, system_dir))
    return f"no configuration: give --config FILE, or put one at {places} (`follower station install` does)"
