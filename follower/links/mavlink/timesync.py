"""Maps the vehicle's time_boot_ms onto our clock.

A vehicle clock is not ours: a simulator in lockstep runs slower than the wall clock on a loaded
machine (PX4 SIH ran at 0.990-0.994), and a process that is stopped and continued (a busy companion
link, a USB hiccup, SIGSTOP) resumes its clock from where it stood. One-way timestamps cannot tell such
a clock from a growing delay; round trips can.

`RoundTrips` uses MAVLink TIMESYNC (both ArduPilot and PX4 answer it): we send our time ts1, the vehicle
answers with its own time tc1 and our ts1. Our time of tc1 lies between sending and the answer; the
midpoint is off by at most half the round trip. A line fitted through the recent samples with the
shortest round trips gives the vehicle clock's offset and rate, so an off-rate clock is followed; a
sample far off the line (a stall, a jump) starts the fit afresh from itself, so the mapping
re-converges with the first answer after the vehicle's return. A delay that grows still shows as
delay: it lengthens the round trip, and half of it at least shows in the mapped age.

`OneWay` is the fallback for a vehicle that does not answer: the lower envelope of (receive - vehicle
time). It follows a drift of at most `max_drift` and, after a stall, stays stale (it cannot know better),
which the supervisor then reports.

`VehicleTime` combines them; no mapped time is ever later than its receive time, and a vehicle time
that jumps back (a reboot) starts both afresh.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

NS = 1e-9


class OneWay:
    def __init__(self, window: float = 10.0, max_drift: float = 1e-3):
        self.window = window  # s of our clock
        self.max_drift = max_drift  # s/s: 1000 ppm, ten times a poor crystal's error
        self._offsets: deque[tuple[float, float]] = deque()  # (received, offset), offsets increasing
        self._offset: float | None = None  # the estimate in use, and when it was set
        self._offset_at = 0.0

    def reset(self) -> None:
        self._offsets.clear()
        self._offset = None

    def offset(self, vehicle: float, received: float) -> float:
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
        return self._offset


@dataclass(frozen=True)
class _Sample:
    ours: float  # midpoint of the round trip, our clock
    vehicle: float  # the vehicle's time then
    rtt: float


class RoundTrips:
    """Offset and rate of the vehicle clock from TIMESYNC round trips. Pure: times are passed in."""

    PENDING = 16  # requests remembered (one answer each)
    MAX_RTT = 0.5  # s: a longer round trip says little (and one that spans a stall says nothing)
    WINDOW = 20.0  # s of our clock the fit looks back
    MIN_SPAN = 2.0  # s of vehicle time before a rate is fitted (until then: rate 1)
    MAX_RATE_ERROR = 0.05  # a fitted rate further from 1 than this is not believed
    # A sample further off the line than JUMP, its own round trip and FOLLOW times the vehicle time since
    # the last sample (what a clock off by up to 3 % drifts meanwhile) starts the fit afresh.
    JUMP = 0.02  # s
    FOLLOW = 0.03
    MAX_AGE = 5.0  # s without a sample before the mapping is no longer trusted

    def __init__(self):
        self._pending: deque[int] = deque(maxlen=self.PENDING)
        self._samples: deque[_Sample] = deque()
        self._fit: tuple[float, float] | None = None  # ours = a + b * vehicle
        self.last_sample: float | None = None
        self.restarts = 0  # fits started afresh after a stall or jump
        self.ignored = 0  # answers to no request of ours, or too slow

    def reset(self) -> None:
        self._samples.clear()
        self._fit = None
        self.last_sample = None

    def request(self, now: float) -> int:
        """ts1 for a TIMESYNC request sent now (ns of our clock)."""
        ts1 = int(now / NS)
        self._pending.append(ts1)
        return ts1

    def answer(self, tc1_ns: int, ts1_ns: int, now: float) -> bool:
        """The vehicle's answer (its time tc1 to our ts1), received now; whether it was taken."""
        if ts1_ns not in self._pending:
            self.ignored += 1  # not ours, or answered already
            return False
        self._pending.remove(ts1_ns)
        sent = ts1_ns * NS
        rtt = now - sent
        if not 0.0 <= rtt <= self.MAX_RTT:
            self.ignored += 1
            return False
        sample = _Sample(sent + rtt / 2.0, tc1_ns * NS, rtt)
        samples = self._samples
        if samples:
            miss = abs(sample.ours - self._map(sample.vehicle))
            drift = self.FOLLOW * abs(sample.vehicle - samples[-1].vehicle)
            if miss > self.JUMP + sample.rtt + drift or sample.vehicle < samples[-1].vehicle:
                samples.clear()
                self.restarts += 1
        samples.append(sample)
        while samples[0].ours < now - self.WINDOW:
            samples.popleft()
        self._fit = self._line(samples, self._fit[1] if self._fit else 1.0)
        self.last_sample = now
        return True

    def to_clock(self, vehicle: float, received: float) -> float | None:
        if self._fit is None or received - self.last_sample > self.MAX_AGE:
            return None
        return self._map(vehicle)

    @property
    def rate(self) -> float | None:
        """The vehicle clock's rate against ours (vehicle seconds per second of ours)."""
        return None if self._fit is None else 1.0 / self._fit[1]

    def _map(self, vehicle: float) -> float:
        a, b = self._fit
        return a + b * vehicle

    @classmethod
    def _line(cls, samples, slope: float) -> tuple[float, float]:
        """ours = a + b * vehicle through the samples with the shortest round trips; too short a span
        keeps the slope known so far (1 at first)."""
        best = min(s.rtt for s in samples)
        good = [s for s in samples if s.rtt <= 2.0 * best + 0.002]  # the shortest round trips say most
        if good[-1].vehicle - good[0].vehicle >= cls.MIN_SPAN:
            n = len(good)
            mv = sum(s.vehicle for s in good) / n
            mo = sum(s.ours for s in good) / n
            var = sum((s.vehicle - mv) ** 2 for s in good)
            b = sum((s.vehicle - mv) * (s.ours - mo) for s in good) / var
            if abs(b - 1.0) <= cls.MAX_RATE_ERROR:
                return mo - b * mv, b
        latest = good[-1]  # the least extrapolated
        return latest.ours - slope * latest.vehicle, slope


class VehicleTime:
    def __init__(self, reboot_jump: float = 1.0, **one_way):
        self.reboot_jump = reboot_jump  # s backwards in vehicle time that count as a reboot
        self.reboots = 0
        self.round_trips = RoundTrips()
        self.one_way = OneWay(**one_way)
        self._last_vehicle: float | None = None

    def to_clock(self, vehicle_ms: int, received: float) -> float:
        """Our clock's time of a vehicle timestamp received at `received`; never later than `received`."""
        vehicle = vehicle_ms / 1000.0
        if self._last_vehicle is not None and vehicle < self._last_vehicle - self.reboot_jump:
            self.one_way.reset()
            self.round_trips.reset()
            self.reboots += 1
        self._last_vehicle = vehicle
        one_way = vehicle + self.one_way.offset(vehicle, received)
        mapped = self.round_trips.to_clock(vehicle, received)
        return min(received, one_way if mapped is None else mapped)

    def health(self) -> dict:
        rt = self.round_trips
        return {"source": "timesync" if rt.last_sample is not None else "one-way", "rate": rt.rate,
                "restarts": rt.restarts, "reboots": self.reboots}
