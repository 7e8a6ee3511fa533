"""The daemon's configuration: pydantic models loaded from a TOML file (see configs/).

Every model forbids unknown keys, and every number has a range, so a typo or a bad value is refused
at start with one line that names the key, rather than flying with a default the operator did not mean.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated, Literal, Union
from urllib.parse import urlparse

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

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
    kind: Literal["rtsp", "sdp"]
    url: str = Field(min_length=1, description="rtsp://host/path or the path of an SDP file")
    open_timeout_ms: int = Field(3000, gt=0, le=60000)
    read_timeout_ms: int = Field(500, gt=0, le=60000)


class SimLink(_Model):
    kind: Literal["sim"] = "sim"


class MavlinkLink(_Model):
    kind: Literal["mavlink"]
    address: str = Field("udpin:127.0.0.1:14550", min_length=1)
    autopilot: Literal["ardupilot", "px4"] = "ardupilot"
    system_id: int = Field(255, ge=1, le=255, description="our MAVLink system id")
    deadman_ms: float = Field(500.0, gt=0.0, le=3000.0, description="the vehicle's own timeout is longer")


class BebopLink(_Model):
    kind: Literal["bebop"]
    host: str = Field("192.168.42.1", min_length=1)
    discovery_port: int = Field(44444, gt=0, lt=65536)
    d2c_port: int = Field(43210, gt=0, lt=65536)
    deadman_ms: float = Field(150.0, gt=0.0, le=1000.0)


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


Video = Annotated[Union[SimVideo, StreamVideo], Field(discriminator="kind")]
Link = Annotated[Union[SimLink, MavlinkLink, BebopLink], Field(discriminator="kind")]


class Config(_Model):
    daemon: DaemonSection = DaemonSection()
    video: Video = SimVideo()
    link: Link = SimLink()
    policies: PoliciesSection = PoliciesSection()
    controller: ControllerParams = ControllerParams()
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
