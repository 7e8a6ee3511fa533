"""What the tick needs from a camera and from a vehicle link. Implementations live in follower.video,
follower.links and follower.sim; tests use the simulated ones (real implementations, not mocks)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from follower.core.types import Odometry


@dataclass(frozen=True, slots=True)
class Frame:
    image: np.ndarray  # (60, 108, 3) RGB uint8, already preprocessed
    time: float  # capture time on the daemon's clock, s
    seq: int  # increases by one per decoded frame


@dataclass(frozen=True, slots=True)
class OdometrySample:
    odometry: Odometry
    time: float  # when the vehicle measured it, on the daemon's clock, s
    landed: bool = False


class FrameSource(Protocol):
    def latest(self) -> Frame | None:
        """The newest frame, or None if none has arrived yet. Never blocks."""

    def close(self) -> None: ...


class Link(Protocol):
    def latest(self) -> OdometrySample | None:
        """The newest odometry, or None if none has arrived yet. Never blocks."""

    def send(self, command: np.ndarray, now: float) -> None:
        """Send a fenced (ax, ay, vz, wz) SI command; the adapter converts to vehicle units."""

    def hover(self, now: float) -> None:
        """Send the vehicle's own hover (level, hold altitude, no yaw rate)."""

    def land(self, now: float) -> None: ...

    def close(self) -> None: ...
