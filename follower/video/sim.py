"""The simulated camera: renders what a SimFlight's front camera saw `camera_latency` ago, at a fixed
frame rate, and hands out only the newest frame, as the real video sources do."""

from __future__ import annotations

from follower.daemon.interfaces import Frame
from follower.sim.flight import SimFlight


class SimCamera:
    def __init__(self, flight: SimFlight, clock, *, fps: float = 30.0):
        self.flight = flight
        self.clock = clock
        self.frame_period = 1.0 / fps
        self._frame: Frame | None = None
        self._seq = 0

    def latest(self) -> Frame | None:
        f = self.flight
        f.advance_to(self.clock.now())
        capture, _ = f.snapshot(f.camera_latency)
        due = self._frame is None or f.to_clock(capture) >= self._frame.time + self.frame_period - 1e-6
        if due:
            t, image = f.render_delayed()
            self._frame = Frame(image=image, time=f.to_clock(t), seq=self._seq)
            self._seq += 1
        return self._frame

    def close(self) -> None:
        pass
