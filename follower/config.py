"""The daemon's configuration: pydantic models loaded from a TOML file (see configs/).

Every model forbids unknown keys, and every number has a range, so a typo or a bad value is refused
at start with one line that names the key, rather than flying with a default the operator did not mean.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated, Literal, Union
from urllib.parse import urlparse

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, ValidationError, field_validator, model_validator

from follower.core import controller as C
from follower.core.fence import Fence
from follower.tomlfile import read_toml


class ConfigError(Exception):
    """A configuration file that cannot be used; str() is one line naming the file, key and value."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DaemonSection(_Model):
    rate_hz: float = Field(30.0, gt=0.0, le=200.0, description="tick rate")
    inference_deadline_ms: float = Field(25.0, gt=0.0, le=1000.0, description="a later policy output gives hover")


class ControllerParams(_Model):
    """Parameters of controller C (follower.core.controller), used by A1 and for labels."""

    distance: float = Field(C.DISTANCE, gt=0.0, le=10.0)
    tau: float = Field(C.TAU, gt=0.0, le=10.0)
    eta: float = Field(C.ETA, gt=0.0, le=10.0)
    delay: float = Field(C.DELAY, ge=0.0, le=2.0)
    v_max: float = Field(C.V_MAX, gt=0.0, le=10.0)
    a_max: float = Field(C.A_MAX, gt=0.0, le=10.0)
    w_max: float = Field(C.W_MAX, gt=0.0, le=10.0)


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
    open_timeout_ms: int = Field(3000, gt=0, le=60000)
    read_timeout_ms: int = Field(500, gt=0, le=60000, description="a frozen stream is noticed after 2-3x this")
    # About one frame period plus a few ms on loopback at 30 fps (bench/video_latency.py); too high is the
    # safe side: frames then look older than they are.
    latency_ms: float = Field(40.0, ge=0.0, le=2000.0, description="glass to decoded of the fastest frames")
    lost_after_ms: float = Field(500.0, gt=0.0, le=60000.0, description="no frame for this long: the video is lost")
    reconnect_min_ms: float = Field(100.0, gt=0.0, le=60000.0, description="first wait before reopening")
    reconnect_max_ms: float = Field(5000.0, gt=0.0, le=60000.0, description="the doubling wait stops here")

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
    deadman_ms: float = Field(500.0, gt=0.0, le=3000.0, description="the vehicle's own timeout is longer")
    heartbeat_timeout_s: float = Field(1.5, ge=0.5, le=10.0, description="no HEARTBEAT this long: link lost")
    telemetry_hz: float = Field(30.0, ge=1.0, le=100.0, description="ATTITUDE and LOCAL_POSITION_NED rate asked for")
    max_tilt_deg: float = Field(20.0, gt=0.0, le=45.0, description="ArduPilot: largest roll or pitch commanded")
    yaw_lead_deg: float = Field(30.0, gt=0.0, le=90.0, description="ArduPilot: furthest the yaw target leads the yaw")
    wpnav_speed_up: float = Field(2.5, gt=0.0, le=10.0, description="ArduPilot: m/s climb at thrust 1 (its WPNAV_SPEED_UP)")
    wpnav_speed_dn: float = Field(1.5, gt=0.0, le=10.0, description="ArduPilot: m/s descent at thrust 0 (WPNAV_SPEED_DN)")
    velocity_tau_s: float = Field(0.5, gt=0.0, le=5.0, description="PX4: velocity setpoint = v + a * tau")
    takeoff_altitude_m: float = Field(1.2, ge=0.3, le=10.0, description="height above the ground to take off to")
    takeoff_climb_mps: float = Field(0.5, gt=0.0, le=2.5, description="ArduPilot: climb rate of the takeoff")

    @model_validator(mode="after")
    def _within_vehicle_limits(self) -> "MavlinkLink":
        if self.autopilot == "px4" and self.deadman_ms > 800.0:
            raise ValueError(
                f"link.deadman_ms = {self.deadman_ms:g}: PX4 leaves OFFBOARD after 1 s without setpoints; use at most 800"
            )
        if self.takeoff_climb_mps > self.wpnav_speed_up:
            raise ValueError(
                f"link.takeoff_climb_mps = {self.takeoff_climb_mps:g} exceeds link.wpnav_speed_up = {self.wpnav_speed_up:g}"
            )
        return self


class BebopLink(_Model):
    """Parrot Bebop 2 over ARSDK3 (follower.links.bebop)."""

    kind: Literal["bebop"]
    host: str = Field("192.168.42.1", min_length=1)
    discovery_port: int = Field(44444, gt=0, lt=65536)
    d2c_port: int = Field(43210, gt=0, lt=65536, description="UDP port we receive the drone's data on")
    deadman_ms: float = Field(150.0, gt=0.0, le=1000.0, description="no send()/hover() this long: send hover")
    handshake_timeout_ms: float = Field(3000.0, ge=100.0, le=60000.0)
    link_timeout_ms: float = Field(1000.0, ge=200.0, le=10000.0, description="no data this long: link lost (navdata is 5 Hz)")
    odometry_lag_ms: float = Field(50.0, ge=0.0, le=1000.0, description="the drone's velocity is this old when it arrives")
    stream_port: int = Field(55004, gt=0, lt=65536, description="UDP port the drone streams H.264 RTP to")
    stream_control_port: int = Field(55005, gt=0, lt=65536, description="its RTCP port")
    sdp_path: Path | None = Field(None, description="write the SDP file of the video stream here on connect")
    pose_feed: str | None = Field(None, pattern=r"^[^:\s]+:\d{1,5}$",
                                  description="HOST:PORT to receive an external pose (UDP JSON) instead of dead reckoning")
    pose_max_age_ms: float = Field(300.0, gt=0.0, le=5000.0, description="an older external pose falls back to dead reckoning")


class PoliciesSection(_Model):
    dir: Path = Path("policies")
    load: list[str] = Field(default_factory=lambda: ["a1", "a2", "a3"], min_length=1)
    active: str = "a1"

    @model_validator(mode="after")
    def _active_is_loaded(self) -> "PoliciesSection":
        if self.active not in self.load:
            raise ValueError(f"policies.active={self.active!r} is not among policies.load={self.load}")
        return self


def _is_loopback(endpoint: str) -> bool:
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    host = urlparse(endpoint).hostname or ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ConsoleSection(_Model):
    command: str = Field("tcp://127.0.0.1:5555", description="REP socket for commands")
    status: str = Field("tcp://127.0.0.1:5556", description="PUB socket streaming status at 10 Hz")
    curve_secret_key: Path | None = Field(None, description="server key file from `follower console keys`")
    curve_authorized_keys: Path | None = Field(None, description="folder of the clients' public keys")

    @model_validator(mode="after")
    def _remote_needs_curve(self) -> "ConsoleSection":
        remote = [e for e in (self.command, self.status) if not _is_loopback(e)]
        if remote and (self.curve_secret_key is None or self.curve_authorized_keys is None):
            raise ValueError(
                f"console binds {remote[0]} beyond loopback: set console.curve_secret_key and "
                "console.curve_authorized_keys (generate them with `follower console keys`)"
            )
        return self


class LogSection(_Model):
    dir: Path = Path("runs/flights")
    frames: bool = Field(True, description="record the 108x60 frames (JPEG) for replay")


class _PluginSection(BaseModel):
    """A [video] or [link] of a kind a third-party package adds (entry points `follower.video`,
    `follower.links`): its other keys are that adapter's to check."""

    model_config = ConfigDict(extra="allow", frozen=True)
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


_TAGGED = ("video", "link")  # discriminated unions: pydantic puts the tag in the error's location


def _describe(error: dict) -> str:
    loc = [str(part) for part in error["loc"]]
    if len(loc) > 2 and loc[0] in _TAGGED:
        del loc[1]
    key = ".".join(loc)
    message = error["msg"].removeprefix("Value error, ")
    value = error.get("input")
    if error["type"] == "extra_forbidden":
        return f"unknown key {key!r} (= {value!r})"
    if error["type"] == "missing":
        return f"missing key {key!r}"
    if error["type"] == "union_tag_invalid":
        return f"{key}.kind = {value.get('kind')!r}: must be one of {error['ctx']['expected_tags']}"
    if isinstance(value, dict):
        return message  # a check across keys: its message names them
    return f"{key} = {value!r}: {message}"


def parse_config(data: dict, source: str = "<config>") -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        more = len(exc.errors()) - 1
        tail = f" (and {more} more)" if more else ""
        raise ConfigError(f"{source}: {_describe(first)}{tail}") from None


def load_config(path: str | Path) -> Config:
    """Load and validate a TOML configuration; raises ConfigError with one readable line."""
    return parse_config(read_toml(path, ConfigError), str(path))
