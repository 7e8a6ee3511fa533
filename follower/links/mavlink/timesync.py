"""Maps the vehicle's time_boot_ms onto our clock.

Every message is received some time after the vehicle stamped it: transport delay plus queueing, never
less than zero. The smallest (receive - vehicle time) over a recent window is therefore the offset seen
by the fastest delivery, the best estimate of the clocks' true offset (a lower envelope); the window
lets it follow a slow drift between the two clocks. The estimate may fall at once (a faster delivery
shows the offset is smaller) but rises no faster than `max_drift` (s per s): a delay that grows and
stays (a congested radio) is then still seen as delay, never taken for a clock offset, so old odometry
is never mistaken for fresh. A vehicle time that jumps back means the vehicle rebooted, and the
estimate starts over.
"""

from __future__ import annotations

from collections import deque


class VehicleTime:
    def __init__(self, window: float = 10.0, reboot_jump: float = 1.0, max_drift: float = 1e-3):
        self.window = window  # s of our clock
        self.reboot_jump = reboot_jump  # s backwards in vehicle time that count as a reboot
        self.max_drift = max_drift  # s/s: 1000 ppm, ten times a poor crystal's error
        self.reboots = 0
        self._offsets: deque[tuple[float, float]] = deque()  # (received, offset), offsets increasing
        self._last_vehicle: float | None = None
        self._offset: float | None = None  # the estimate in use, and when it was set
        self._offset_at = 0.0

    def to_clock(self, vehicle_ms: int, received: float) -> float:
        """Our clock's time of a vehicle timestamp received at `received`; never later than `received`."""
        vehicle = vehicle_ms / 1000.0
        if self._last_vehicle is not None and vehicle < self._last_vehicle - self.reboot_jump:
            self._offsets.clear()
            self._offset = None
            self.reboots += 1
        self._last_vehicle = vehicle
        offset = received - vehicle
        offsets = self._offsets
        while offsets and offsets[-1][1] >= offset:
            offsets.pop()
        offsets.append((received, offset))
        while offsets[0][0] < received - self.window:
            offsets.popleft()
        envelope = offsets[0][1]
        if self._offset is None or envelope <= self._offset:
            self._offset = envelope
        else:
            self._offset = min(envelope, self._offset + self.max_drift * (received - self._offset_at))
        self._offset_at = received
        return vehicle + self._offset
