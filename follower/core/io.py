"""The I/O contracts every camera and vehicle link implements, and what the tick learns from them.

Implementations: follower.video (RTSP, SDP/RTP), follower.links (MAVLink, ARSDK3) and the simulated
world (follower.sim.devices). They depend on this module only; the daemon wires them together.

The vehicle links derive from follower.links.base.LinkBase (one clock, one dead-man, one check of
operator actions, one set of counters). A source or a link is an object with an `async run()` task (receive, heartbeats, reconnect with
backoff; it returns when `close()` is called or is cancelled), and synchronous accessors the tick
calls: `latest()` and `health(now)` never block and never do I/O, they read what `run()` stored.
Times are on the daemon's clock (its `now()`), in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol, runtime_checkable

import numpy as np

from follower.core.types import Control, Odometry


class Connection(StrEnum):
    CONNECTING = "connecting"  # never heard from the peer yet
    CONNECTED = "connected"  # heard from it recently
    LOST = "lost"  # heard from it once, not any more


@dataclass(frozen=True, slots=True)
class Frame:
    image: np.ndarray  # (60, 108, 3) RGB uint8, already preprocessed
    time: float  # capture time, on the daemon's clock (the camera's own time, mapped, where known)
    seq: int  # increases by one per decoded frame
    received: float | None = None  # when our process had it decoded; None = same as `time`
    # Why the source judged the picture unusable (its size was not the stream's, or below the minimum):
    # the supervisor treats the frame as corrupt, so it is never flown on.
    fault: str | None = None
    arrived: float | None = None  # when its last packet was in, before decoding; None where the decoder does not say


@dataclass(frozen=True, slots=True)
class OdometrySample:
    odometry: Odometry
    time: float  # when the vehicle measured it, mapped onto the daemon's clock
    received: float | None = None  # when it reached us; None = same as `time`
    landed: bool = False
    implausible: str | None = None  # why the link judged it physically impossible (core.plausibility); None: fine


@dataclass(frozen=True, slots=True)
class Battery:
    """The vehicle's battery as it reports it; None where it does not say."""

    voltage_v: float | None = None
    remaining_pct: float | None = None  # 0-100

    def as_dict(self) -> dict:
        return {"voltage_v": self.voltage_v, "remaining_pct": self.remaining_pct}


@dataclass(frozen=True, slots=True)
class VehicleMessage:
    """Something the vehicle said in its own words (MAVLink STATUSTEXT, a Bebop alert)."""

    time: float  # daemon clock, when received
    severity: str  # EMERGENCY ALERT CRITICAL ERROR WARNING NOTICE INFO DEBUG (MAVLink's names)
    text: str

    def as_dict(self) -> dict:
        return {"time": self.time, "severity": self.severity, "text": self.text}


@dataclass(frozen=True, slots=True)
class LinkHealth:
    """What the supervisor and the console need to know about the vehicle link."""

    connection: Connection
    last_receive: float | None = None  # daemon clock time of the last valid message from the vehicle
    accepts_commands: bool = False  # right mode, armed and airborne: our movement commands act
    reason: str = ""  # why it does not accept commands (or why the link is not connected)
    mode: str | None = None  # the vehicle's flight mode by name (GUIDED_NOGPS, OFFBOARD, hovering, ...)
    armed: bool | None = None
    airborne: bool | None = None
    detail: dict = field(default_factory=dict)  # adapter-specific figures (autopilot, counters, ...)
    battery: Battery | None = None
    messages: tuple[VehicleMessage, ...] = ()  # the vehicle's last few messages, oldest first
    # Why flying is unsafe because of what the vehicle itself does if our link dies (it would land, fall
    # or fly on instead of holding where it is); None when it holds or the link cannot tell.
    link_loss_hazard: str | None = None

    def as_dict(self) -> dict:
        return {
            "connection": self.connection.value,
            "last_receive": self.last_receive,
            "accepts_commands": self.accepts_commands,
            "reason": self.reason,
            "mode": self.mode,
            "armed": self.armed,
            "airborne": self.airborne,
            "battery": self.battery.as_dict() if self.battery else None,
            "messages": [m.as_dict() for m in self.messages],
            "link_loss_hazard": self.link_loss_hazard,
            **self.detail,
        }


@dataclass(frozen=True, slots=True)
class VideoHealth:
    connection: Connection
    last_receive: float | None = None
    frames: int = 0  # frames decoded since start
    dropped: int = 0  # corrupt or undecodable frames dropped
    reconnects: int = 0
    reason: str = ""
    detail: dict = field(default_factory=dict)
    wrong_size: int = 0  # frames (among `frames`) whose picture had the wrong size: marked Frame.fault

    def as_dict(self) -> dict:
        return {
            "connection": self.connection.value,
            "last_receive": self.last_receive,
            "frames": self.frames,
            "dropped": self.dropped,
            "wrong_size": self.wrong_size,
            "reconnects": self.reconnects,
            "reason": self.reason,
            **self.detail,
        }


# Operator actions on the vehicle itself, sent only on an operator's console command, never on the
# daemon's own initiative. A link refuses those it does not support with a reason.
VEHICLE_ACTIONS = ("arm", "disarm", "takeoff", "guided", "emergency")


@runtime_checkable
class FrameSource(Protocol):
    async def run(self) -> None:
        """Receive and decode until close(); reconnect with backoff."""

    def latest(self) -> Frame | None:
        """The newest frame, or None if none has arrived yet. Never blocks."""

    # Optional: `subscribe(callback)`: call `callback()` in the loop's thread each time a new frame is
    # stored, so that the tick runs on it (frame-triggered). A source without it is ticked on the
    # daemon's own clock at daemon.rate_hz.

    def health(self, now: float) -> VideoHealth: ...

    def close(self) -> None: ...


@runtime_checkable
class Link(Protocol):
    async def run(self) -> None:
        """Receive, send heartbeats, keep the dead-man, reconnect with backoff, until close()."""

    def latest(self) -> OdometrySample | None:
        """The newest odometry, or None if none has arrived yet. Never blocks."""

    def health(self, now: float) -> LinkHealth: ...

    def send(self, control: Control, now: float) -> None:
        """Send a fenced command (SI units, yaw frame); the adapter converts to vehicle units. The real
        adapters (follower.links.base) also take its array form (ax, ay, vz, wz), as the tick still hands
        it, and convert it once. An adapter may return what it sent, in the vehicle's units, as a dict
        (the flight log records it)."""

    def hover(self, now: float) -> None:
        """Send the vehicle's own hover (level, hold altitude, no yaw rate); may return it as send() does."""

    def land(self, now: float) -> None: ...

    def vehicle(self, action: str, now: float) -> tuple[bool, str]:
        """An operator's action (one of VEHICLE_ACTIONS): (accepted, one readable sentence)."""

    def close(self) -> None: ...
