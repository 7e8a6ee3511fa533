"""The vehicle-time mapping, as a pure unit: vehicle clocks off-rate, stalled, jumping, with jitter and with
a delay that grows and stays, driven by plain numbers (our clock, the vehicle's, and the wire's delays)."""

from __future__ import annotations

import numpy as np
import pytest

from follower.links.mavlink.timesync import NS, RoundTrips, VehicleTime

TELEMETRY = 1.0 / 30.0
SYNC = 0.5  # s between TIMESYNC requests (the link's rate)


class Wire:
    """A vehicle whose clock is `vehicle(t)` (t: our clock), reached over a wire whose one-way delays at
    our time t are `up(t)` and `down(t)`; `answers`: whether it answers TIMESYNC."""

    def __init__(self, vehicle, up=lambda t: 0.002, down=lambda t: 0.002, answers=True):
        self.vehicle, self.up, self.down, self.answers = vehicle, up, down, answers

    def fly(self, seconds: float, time: VehicleTime | None = None, running=lambda t: True):
        """Our (received, mapped, true measurement time) of every telemetry message, in order."""
        time = time or VehicleTime()
        events = []  # (our receive time, kind, payload)
        for t in np.arange(0.0, seconds, TELEMETRY):
            if running(t):
                events.append((t + self.down(t), "telemetry", (self.vehicle(t), t)))
        for t in np.arange(0.0, seconds, SYNC):
            events.append((t, "request", None))
        events.sort(key=lambda e: e[0])
        out, answers = [], []
        i = 0
        while i < len(events) or answers:
            if answers and (i >= len(events) or answers[0][0] <= events[i][0]):
                received, tc1, ts1 = answers.pop(0)
                time.round_trips.answer(tc1, ts1, received)
                continue
            received, kind, payload = events[i]
            i += 1
            if kind == "telemetry":
                vehicle, measured = payload
                mapped = time.to_clock(int(round(vehicle * 1000.0)), received)
                out.append((received, mapped, measured))
            elif self.answers:
                ts1 = time.round_trips.request(received)
                at = received + self.up(received)
                while not running(at):  # a stopped vehicle answers when it continues
                    at += 0.01
                answers.append((at + self.down(at), int(self.vehicle(at) / NS), ts1))
                answers.sort(key=lambda a: a[0])
        return time, out


def ages(out, since: float = 0.0):
    """(mapped age, true age) of the messages received after `since`."""
    return [(received - mapped, received - measured) for received, mapped, measured in out if received >= since]


@pytest.mark.parametrize("rate", [0.98, 0.990, 0.994, 1.0, 1.0002, 1.02])
def test_an_off_rate_vehicle_clock_is_followed(rate):
    _, out = Wire(lambda t: 100.0 + rate * t).fly(300.0)
    errors = [abs(mapped - true) for mapped, true in ages(out, since=3.0)]
    assert max(errors) < 0.01  # within 10 ms after 5 minutes, where the one-way envelope drifts 5-20 ms/s


def test_the_one_way_envelope_alone_goes_stale_on_an_off_rate_clock():
    # What the daemon did on PX4 SIH before round trips: the odometry grew older by about 5 ms every second.
    _, out = Wire(lambda t: 0.994 * t, answers=False).fly(120.0)
    assert ages(out)[-1][0] > 0.5


def test_after_a_stall_the_mapping_reconverges_within_a_second():
    # The vehicle stops for 2 s at t = 30 and continues from where its clock stood.
    def vehicle(t):
        return 0.994 * (t if t < 30.0 else max(30.0, t - 2.0))

    _, out = Wire(vehicle).fly(60.0, running=lambda t: not 30.0 <= t < 32.0)
    after = ages(out, since=33.0)
    assert after, "telemetry resumed"
    assert max(abs(m - t) for m, t in after) < 0.01
    # Nothing stale is ever taken as fresh, during the return either.
    assert all(m >= t - 0.003 for m, t in ages(out))


def test_a_vehicle_clock_that_jumps_forward_is_followed():
    _, out = Wire(lambda t: t if t < 20.0 else t + 5.0).fly(40.0)
    assert max(abs(m - t) for m, t in ages(out, since=21.0)) < 0.01


def test_jitter_does_not_move_the_mapping_much():
    rng = np.random.default_rng(3)
    jitter = lambda t: 0.002 + float(rng.exponential(0.01))  # noqa: E731
    time, out = Wire(lambda t: 0.99 * t + 7.0, up=jitter, down=jitter).fly(120.0)
    errors = [m - t for m, t in ages(out, since=5.0)]
    assert np.percentile(np.abs(errors), 99) < 0.04
    assert time.round_trips.rate == pytest.approx(0.99, abs=2e-3)


def test_a_delay_that_grows_and_stays_is_seen_as_delay():
    # The downlink congests at t = 20: 0.4 s more delay, for good. At least half of it shows in the age,
    # so the supervisor still sees the odometry getting old.
    down = lambda t: 0.002 if t < 20.0 else 0.402  # noqa: E731
    _, out = Wire(lambda t: 0.994 * t, down=down).fly(60.0)
    late = ages(out, since=30.0)
    assert min(m for m, _ in late) > 0.19
    assert all(m <= t + 0.003 for m, t in late)  # never older than it is by more than the wire's jitter


def test_a_reboot_starts_afresh():
    time, out = Wire(lambda t: t + 50.0 if t < 20.0 else t - 20.0).fly(40.0)
    assert time.reboots == 1
    assert max(abs(m - t) for m, t in ages(out, since=21.0)) < 0.01


def test_no_mapped_time_is_later_than_its_receipt():
    _, out = Wire(lambda t: 1.03 * t).fly(30.0)  # a clock outside the fitted range: mapped by the envelope
    assert all(mapped <= received for received, mapped, _ in out)


def test_answers_to_nobodys_request_are_ignored():
    rt = RoundTrips()
    assert not rt.answer(int(5.0 / NS), int(1.0 / NS), 1.001)
    ts1 = rt.request(1.0)
    assert rt.answer(int(5.0 / NS), ts1, 1.002)
    assert not rt.answer(int(5.0 / NS), ts1, 1.003)  # answered already
    assert rt.ignored == 2
    ts1 = rt.request(2.0)
    assert not rt.answer(int(6.0 / NS), ts1, 2.0 + RoundTrips.MAX_RTT + 0.1)  # too slow to say anything
