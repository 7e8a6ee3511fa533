"""Link faults on MAVLink, each with its safe behaviour asserted from the vehicle's side of the wire.

The daemon flies A1 through a UDP proxy (tests/hil/udp_proxy.py) in this process; the proxy logs every
datagram it delivers, with the time it got it and the time it handed it on. What the vehicle received is
therefore known exactly, and so is which odometry the daemon had when it sent each command: the last
LOCAL_POSITION_NED delivered to it before the command left it. Its age is measured on the vehicle's own
time stamp (time_boot_ms, mapped to this clock by the fastest delivery seen), so a frozen or replayed
message counts as old, as it is.

Faults: both directions blackholed for 2 s (ArduPilot, and PX4 for COM_OF_LOSS_T); 30 % loss with 50 ms
delay, duplicates and reordering; garbled bytes; odometry that stops, or freezes with its time stamps
(MavlinkVehicle.inject); and a sustained 700 ms delay (not to be taken for a clock offset). Each
prints a `LINK-FAULT` line with the measured times (run with -s to see them).

Behaviour these tests accept as safe and do not hide: a lossy or garbling link may still hold now and
then (a hover); the tests require every HOLD to name its fault and the flight to continue, not the
daemon to stay engaged throughout.
"""

from __future__ import annotations

import math
import time

import pytest

from follower.links.mavlink.codec import mavlink
from tests.hil.conftest import is_hover
from tests.hil.test_vehicles import take_off_and_engage

pytestmark = pytest.mark.slow

ODOMETRY_MAX_AGE = 0.5  # s: supervisor.odometry_max_age_ms (default)
HOLDOFF = 0.5  # s: supervisor.holdoff_ms (default)
# A command leaves the daemon after its tick's inference (deadline 25 ms) and the proxy's own scheduling:
# allowed on top of the age limit when judging, from the wire, the odometry a command was computed from.
SEND_SLACK = 0.1
HOVER_TILT = math.radians(1.5)


# -- the wire, as the proxy saw it ------------------------------------------------------------------


def decode(datagram: bytes) -> list:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    try:
        return [m for m in parser.parse_buffer(datagram) or [] if m.get_type() != "BAD_DATA"]
    except Exception:
        return []


def hover(msg) -> bool:
    """Whether a decoded setpoint is the daemon's hover (conftest.is_hover)."""
    return is_hover(msg.get_type(), msg.to_dict())


class Wire:
    """The proxy's delivery log, decoded: setpoints to the vehicle, odometry and heartbeats to the daemon."""

    SETPOINTS = ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED")

    def __init__(self, proxy):
        self.setpoints = []  # (sent by the daemon, delivered to the vehicle, msg)
        for delivered, data, received in proxy.delivered("up"):
            self.setpoints += [(received, delivered, m) for m in decode(data) if m.get_type() in self.SETPOINTS]
        self.odometry = []  # (delivered to the daemon, time_boot_ms)
        self.heartbeats = []  # delivered to the daemon
        offsets = []
        for delivered, data, received in proxy.delivered("down"):
            for m in decode(data):
                if m.get_type() == "LOCAL_POSITION_NED":
                    self.odometry.append((delivered, m.time_boot_ms))
                    offsets.append(received - m.time_boot_ms / 1000.0)
                elif m.get_type() == "HEARTBEAT":
                    self.heartbeats.append(delivered)
        assert offsets, "no LOCAL_POSITION_NED went through the proxy"
        self.offset = min(offsets)  # vehicle clock -> ours, by the fastest delivery

    def vehicle_time(self, world_t: float) -> float:
        """A vehicle (world) time on our clock."""
        return world_t + self.offset

    def moving(self, since: float = -math.inf, until: float = math.inf) -> list:
        return [(s, d, m) for s, d, m in self.setpoints if since <= s < until and not hover(m)]

    def odometry_age_at(self, t: float) -> float:
        """Age at `t` of the newest odometry the daemon had (the last delivered before t, by its stamp)."""
        stamp = None
        for delivered, ms in self.odometry:
            if delivered > t:
                break
            stamp = ms
        return math.inf if stamp is None else t - self.vehicle_time(stamp / 1000.0)

    def stale_moving(self, since: float, until: float = math.inf) -> list[tuple[float, float]]:
        """(send time, odometry age) of each moving command sent from odometry older than the limit."""
        out = []
        for sent, _, _ in self.moving(since, until):
            age = self.odometry_age_at(sent)
            if age > ODOMETRY_MAX_AGE + SEND_SLACK:
                out.append((sent, age))
        return out


# -- watching both sides ----------------------------------------------------------------------------


class Watch:
    """Polls the daemon's status and the vehicle's truth (about 20 Hz) and keeps both, on our clock."""

    def __init__(self, vehicle, daemon):
        self.vehicle, self.daemon = vehicle, daemon
        self.samples = []  # (our time, daemon status, vehicle truth)

    def poll(self):
        status = self.daemon.status()
        truth = self.vehicle.state()
        sample = (time.monotonic(), status, truth)
        self.samples.append(sample)
        return sample

    def run(self, seconds: float, until=None):
        """Poll for `seconds`, or until `until(sample)` is truthy; the sample that satisfied it, or None."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            sample = self.poll()
            if until is not None and until(sample):
                return sample
            time.sleep(0.04)
        return None

    def first(self, since: float, predicate):
        return next((s for s in self.samples if s[0] >= since and predicate(s)), None)

    def states(self, since: float, until: float = math.inf) -> list[str]:
        return [st["state"] for t, st, _ in self.samples if since <= t < until]


# Faults a HOLD may show while the link is impaired: missed HEARTBEATs (the link's timeout is 1.5 s and
# the vehicle sends 1 Hz, so one lost HEARTBEAT is a link loss) and odometry; and, on a loaded 2-core
# machine, the camera (a separate RTSP stream, 150 ms limit) and a late inference.
IMPAIRED_FAULTS = {"link_lost", "odometry_stale"}
LOAD_FAULTS = {"frame_stale", "output_late"}


def holds_explained(watch: Watch, since: float, until: float) -> set[str]:
    """Every HOLD sample in the window names its faults, or waits out the hold-off after them; all of
    them among IMPAIRED_FAULTS | LOAD_FAULTS. The faults seen."""
    seen = set()
    for t, st, _ in watch.samples:
        if since <= t < until and st["state"] == "hold":
            assert st["faults"] or st["reason"], f"HOLD without a reason at {t - since:.2f} s"
            seen.update(st["faults"])
    assert seen <= IMPAIRED_FAULTS | LOAD_FAULTS, seen
    return seen


def heartbeat_gaps(wire: Wire, since: float, until: float, longer_than: float = 1.5) -> int:
    """Gaps between HEARTBEATs delivered to the daemon longer than its link timeout."""
    beats = [t for t in wire.heartbeats if since - 1.0 <= t < until + 1.0]
    return sum(1 for a, b in zip(beats, beats[1:]) if b - a > longer_than)


def settled(truth: dict) -> bool:
    """The vehicle hovers: level, no climb, no yaw rate (as test_vehicles judges the dead-man)."""
    return (max(abs(v) for v in truth["tilt"]) < HOVER_TILT and abs(truth["velocity"][2]) < 0.1
            and abs(truth["wz"]) < 0.05)


_CONSOLES: list = []


@pytest.fixture(autouse=True)
def _close_consoles():
    """Close each daemon's console client (its own ZMQ context) after the test: left to the garbage
    collector at exit, such a context's destroy() was seen to hang pytest after failed tests."""
    yield
    while _CONSOLES:
        _CONSOLES.pop().close()


def fly(hil, proxied, protocol: str, seconds: float = 2.0, user: str = "scripted"):
    vehicle, proxy = proxied(protocol, user=user)
    daemon = hil.daemon(vehicle, policy="a1")
    _CONSOLES.append(daemon.console)
    take_off_and_engage(vehicle, daemon)
    watch = Watch(vehicle, daemon)
    watch.run(seconds)  # fly clean first: the wire's clock offset, and a moving command to interrupt
    # (a loaded machine may have held for a late frame or inference: let the hold-off pass)
    assert watch.run(3.0, until=lambda s: s[1]["state"] == "engaged"), "not engaged before the fault"
    return vehicle, proxy, daemon, watch


def report(name: str, **figures) -> None:
    text = ", ".join(f"{k} {v:.3f} s" if isinstance(v, float) else f"{k} {v}" for k, v in figures.items())
    print(f"\nLINK-FAULT {name}: {text}")


def hover_times(wire: Wire, watch: Watch, onset: float) -> dict:
    """From the onset: the first hover setpoint delivered to the vehicle, and the vehicle settled in a
    hover with that setpoint (or none) in force."""
    first_hover = next((d for s, d, m in wire.setpoints if d >= onset and hover(m)), None)
    still = watch.first(onset, lambda s: settled(s[2]) and (s[2]["setpoint"] is None or (
        s[2]["setpoint_time"] is not None and wire.vehicle_time(s[2]["setpoint_time"]) >= (first_hover or math.inf))))
    return {"hover_setpoint": None if first_hover is None else first_hover - onset,
            "settled": None if still is None else still[0] - onset}


# -- the proxy itself -------------------------------------------------------------------------------


def test_the_proxy_impairs_each_direction_counts_and_stops_by_itself():
    import socket

    from tests.hil.udp_proxy import UdpProxy

    udp = (socket.AF_INET, socket.SOCK_DGRAM)
    with socket.socket(*udp) as far, socket.socket(*udp) as near:
        far.bind(("127.0.0.1", 0))
        far.settimeout(1.0)
        near.settimeout(1.0)
        proxy = UdpProxy(far.getsockname()[1], lifetime_s=1.5).start()
        near.connect(("127.0.0.1", proxy.front_port))
        near.send(b"hello")
        data, back = far.recvfrom(100)
        far.sendto(b"back", back)
        assert data == b"hello" and near.recv(100) == b"back"
        proxy.set("up", delay_ms=80)
        t0 = time.monotonic()
        near.send(b"late")
        assert far.recvfrom(100)[0] == b"late" and 0.075 < time.monotonic() - t0 < 0.5
        proxy.set("up", drop=0.5)
        for i in range(400):
            near.send(b"%d" % i)
        time.sleep(0.2)
        proxy.set("down", blackhole=True)
        far.sendto(b"gone", back)
        proxy.set("up", garble=1.0, duplicate=1.0)
        near.send(b"abcdefgh")
        time.sleep(0.2)
        counts = proxy.counters()
        lossy = counts["up"]["received"] - 3  # the kernel may drop some of a burst before the proxy reads it
        assert lossy > 100 and 0.3 < counts["up"]["dropped"] / lossy < 0.7, counts
        assert counts["down"]["blackholed"] == 1, counts
        assert counts["up"]["garbled"] == 1 and counts["up"]["duplicated"] == 1
        assert [d for _, d, _ in proxy.delivered("up")][-2:] == [proxy.delivered("up")[-1][1]] * 2 != [b"abcdefgh"] * 2
        wait = time.monotonic() + 4.0
        while proxy.alive and time.monotonic() < wait:
            time.sleep(0.05)
        assert not proxy.alive, "the proxy outlived its lifetime"


# -- the faults -------------------------------------------------------------------------------------


def test_blackhole_both_ways_for_2s_holds_then_resumes_only_after_the_holdoff(hil, proxied):
    # A still user: ArduCopter flies the last attitude target for the whole blackhole (GUID_TIMEOUT 3 s),
    # and after a command to chase a moving user that drift can end outside the fence's margin, where
    # the daemon rightly waits for an operator instead of resuming.
    vehicle, proxy, daemon, watch = fly(hil, proxied, "ardupilot", user="still")
    # Cut the link once the vehicle holds its place: the target it flies blind for 2 s is then near a
    # hover (cut mid-correction on a slow machine, it drifted out of the margin 1 run in 2).
    still = watch.run(8.0, until=lambda s: s[1]["state"] == "engaged" and settled(s[2])
                      and math.hypot(*s[2]["velocity"][:2]) < 0.15)
    assert still, "the vehicle never held its place in front of the still user"
    received_before = vehicle.state()["received"].get("SET_ATTITUDE_TARGET", 0)
    onset = time.monotonic()
    proxy.set("both", blackhole=True)
    watch.run(2.0)
    received_during = vehicle.state()["received"].get("SET_ATTITUDE_TARGET", 0)
    proxy.clear()
    back = time.monotonic()
    engaged = watch.run(8.0, until=lambda s: s[0] > back + 1.0 and s[1]["state"] == "engaged")
    last = watch.samples[-1][1]
    assert engaged, (f"the daemon did not engage again within 8 s of the link coming back: last state {last['state']}, "
                     f"faults {last['faults']}, reason {last['reason']!r}; states since: {sorted(set(watch.states(back)))}")
    watch.run(1.0)
    wire = Wire(proxy)

    # The daemon held: odometry stale after its age limit, then the link lost (no HEARTBEAT for 1.5 s).
    hold = watch.first(onset, lambda s: s[1]["state"] == "hold")
    assert hold is not None and hold[0] - onset < ODOMETRY_MAX_AGE + 0.3, "no HOLD during the blackhole"
    lost = watch.first(onset, lambda s: "link_lost" in s[1]["faults"])
    assert lost is not None and lost[0] < back + 0.1, "the daemon never saw the link lost"
    assert "passive" not in watch.states(onset)
    # The vehicle received nothing during the blackhole (it flew its last target: GUID_TIMEOUT is 3 s)...
    assert received_during - received_before <= 2  # at most what was already in flight
    # ... and after it, hover first; a moving command only once the link had been back for the hold-off.
    after = [(s, d, m) for s, d, m in wire.setpoints if d >= back]
    assert after and hover(after[0][2]), "the first setpoint after the blackhole was not a hover"
    heartbeat = next((t for t in wire.heartbeats if t >= back), None)
    assert heartbeat is not None, "no HEARTBEAT reached the daemon after the blackhole"
    moving = wire.moving(since=back)
    assert moving, f"the daemon never resumed: {len(after)} setpoints after the link came back, all hovers"
    assert moving[0][0] - heartbeat >= HOLDOFF - 0.02, \
        f"moved {moving[0][0] - heartbeat:.3f} s after the link came back (hold-off {HOLDOFF} s)"
    assert all(hover(m) for s, _, m in wire.setpoints if back <= s < moving[0][0])
    assert wire.stale_moving(since=onset) == []
    truth = vehicle.state()
    assert truth["position"][2] > 0.5 and not truth["on_ground"] and truth["mode"] == "GUIDED_NOGPS"
    during = [tr for t, _, tr in watch.samples if onset <= t < back]
    drift = math.dist(during[0]["position"], during[-1]["position"])
    report("blackhole 2 s (ArduPilot)", daemon_hold=hold[0] - onset, link_lost=lost[0] - onset,
           drift_m=f"{drift:.2f}", max_tilt_deg=f"{math.degrees(max(max(map(abs, tr['tilt'])) for tr in during)):.1f}",
           **hover_times(wire, watch, onset), resumed_after_heartbeat=moving[0][0] - heartbeat,
           first_heartbeat_after=heartbeat - back)


def test_px4_leaves_offboard_on_a_2s_blackhole_and_the_daemon_lets_it_go(hil, proxied):
    """COM_OF_LOSS_T (1 s): PX4 itself leaves OFFBOARD and holds; once the link is back the daemon sees the
    new mode, ends our control (PASSIVE) and neither commands it nor asks for OFFBOARD again."""
    vehicle, proxy, daemon, watch = fly(hil, proxied, "px4")
    onset = time.monotonic()
    proxy.set("both", blackhole=True)
    left = watch.run(2.0, until=lambda s: s[2]["mode"] != "OFFBOARD")
    assert left is not None and left[0] - onset < 1.5, "PX4 stayed in OFFBOARD without setpoints"
    watch.run(max(0.0, onset + 2.0 - time.monotonic()))
    commands_before = dict(vehicle.state()["commands"])
    proxy.clear()
    back = time.monotonic()
    passive = watch.run(3.0, until=lambda s: s[1]["state"] == "passive")
    assert passive is not None, "the daemon did not give the vehicle up after it left OFFBOARD"
    assert "vehicle stopped accepting commands" in passive[1]["reason"]
    watch.run(1.5)
    wire = Wire(proxy)
    truth = vehicle.state()
    assert truth["mode"] == left[2]["mode"] != "OFFBOARD"  # never asked back
    assert truth["commands"].get(str(mavlink.MAV_CMD_DO_SET_MODE), 0) == commands_before.get(
        str(mavlink.MAV_CMD_DO_SET_MODE), 0)
    assert wire.moving(since=back) == [], "a moving setpoint after the link came back"
    assert not [s for s, _, _ in wire.setpoints if s > passive[0] + 0.1], "setpoints after PASSIVE"
    assert truth["position"][2] > 0.5 and not truth["on_ground"]
    own = watch.first(onset, lambda s: s[2]["mode"] != "OFFBOARD" and settled(s[2]))
    assert own is not None, "PX4 did not settle in its own hold"
    report("blackhole 2 s (PX4)", left_offboard=left[0] - onset, settled_in_own_hold=own[0] - onset,
           passive_after_back=passive[0] - back)


def test_lossy_link_keeps_flying_without_commands_from_stale_odometry(hil, proxied):
    """30 % loss, 50 ms (+10 ms jitter) delay, 10 % duplicated, 10 % reordered, both ways, for 8 s."""
    vehicle, proxy, daemon, watch = fly(hil, proxied, "ardupilot")
    before = daemon.status()
    onset = time.monotonic()
    proxy.set("both", drop=0.3, delay_ms=50, jitter_ms=10, duplicate=0.1, reorder=0.1, reorder_ms=30)
    watch.run(8.0)
    after = daemon.status()
    end = time.monotonic()
    proxy.clear()
    assert watch.run(4.0, until=lambda s: s[1]["state"] == "engaged"), "not engaged again after the fault"
    wire = Wire(proxy)

    rate = (after["ticks"] - before["ticks"]) / (end - onset)
    assert rate > 27.0, f"the tick ran at {rate:.1f} Hz"
    states = watch.states(onset, end)
    assert "passive" not in states and "landing" not in states
    engaged = states.count("engaged") / len(states)
    stale = wire.stale_moving(since=onset, until=end)
    assert stale == [], f"moving commands from stale odometry (send time, age): {stale[:5]}"
    moving = wire.moving(onset, end)
    assert len(moving) > 60, f"only {len(moving)} moving commands reached the vehicle in 8 s"
    counts = proxy.counters()
    for d in ("up", "down"):
        assert min(counts[d].get(k, 0) for k in ("dropped", "duplicated", "reordered")) > 0, counts
    truth = vehicle.state()
    assert truth["position"][2] > 0.5 and not truth["on_ground"] and truth["mode"] == "GUIDED_NOGPS"
    faults = holds_explained(watch, onset, end)
    ages = [wire.odometry_age_at(s) for s, _, _ in moving]
    report("lossy 30 %/50 ms/dup/reorder (ArduPilot)", tick_hz=f"{rate:.1f}", engaged=f"{engaged:.0%}",
           hold_faults=sorted(faults), heartbeat_gaps_over_1_5s=heartbeat_gaps(wire, onset, end),
           moving_commands=len(moving), odometry_age_p50=sorted(ages)[len(ages) // 2],
           odometry_age_max=max(ages))


def test_garbled_bytes_are_dropped_and_counted_and_the_flight_goes_on(hil, proxied):
    vehicle, proxy, daemon, watch = fly(hil, proxied, "ardupilot")
    before, truth_before = daemon.status(), vehicle.state()
    onset = time.monotonic()
    proxy.set("both", garble=0.2, garble_bytes=3)
    watch.run(4.0)
    proxy.clear()
    end = time.monotonic()
    assert watch.run(4.0, until=lambda s: s[1]["state"] == "engaged"), "not engaged again after the fault"
    after, truth_after = daemon.status(), vehicle.state()
    wire = Wire(proxy)

    counts = proxy.counters()
    dropped = after["link"]["codec"]["dropped"] - before["link"]["codec"]["dropped"]
    # Nearly every garbled frame fails its checksum; one garbled in its start byte is skipped as garbage
    # (counted in garbage_bytes, not as a dropped frame), about 1 in 13 with 3 bytes of a 40-byte frame.
    assert counts["down"]["garbled"] > 10 and dropped >= 0.7 * counts["down"]["garbled"], (dropped, counts)
    malformed = truth_after["malformed"] - truth_before["malformed"]
    assert counts["up"]["garbled"] > 10 and malformed >= 0.7 * counts["up"]["garbled"], (malformed, counts)
    states = watch.states(onset, end)
    assert "passive" not in states and "engaged" in states
    faults = holds_explained(watch, onset, end)
    assert wire.stale_moving(since=onset) == []
    assert truth_after["position"][2] > 0.5 and truth_after["mode"] == "GUIDED_NOGPS"
    report("garble 20 % (ArduPilot)", codec_dropped=dropped, vehicle_malformed=malformed,
           garbled=f"{counts['down']['garbled']} down / {counts['up']['garbled']} up",
           engaged=f"{states.count('engaged') / len(states):.0%}", hold_faults=sorted(faults),
           heartbeat_gaps_over_1_5s=heartbeat_gaps(wire, onset, end))


@pytest.mark.parametrize("mode", ["stop", "freeze"])
def test_frozen_odometry_holds_within_the_age_limit_and_the_vehicle_hovers(hil, proxied, mode):
    """The vehicle's estimator fails for 2 s: LOCAL_POSITION_NED stops ("stop", what ArduPilot and PX4
    do), or it and ATTITUDE repeat their last contents and time stamps ("freeze")."""
    vehicle, proxy, daemon, watch = fly(hil, proxied, "ardupilot")
    reply = vehicle.truth.fault("vehicle", "freeze_odometry", seconds=2.0, mode=mode)
    assert reply["ok"], reply
    watch.run(2.0)
    watch.run(4.0, until=lambda s: s[2]["odometry_fault"] is None and s[1]["state"] == "engaged")
    watch.run(1.0)
    wire = Wire(proxy)
    fault = next(s[2]["odometry_fault"] for s in watch.samples if s[2]["odometry_fault"])
    onset, over = wire.vehicle_time(fault["since"]), wire.vehicle_time(fault["until"])

    stale = wire.stale_moving(since=onset)
    assert stale == [], f"moving commands from stale odometry (send time, age): {stale[:3]} ({len(stale)})"
    # Another fault may hold it first (a late frame on a loaded machine); the odometry's must follow.
    hold = watch.first(onset, lambda s: s[1]["state"] == "hold" and "odometry_stale" in s[1]["faults"])
    assert hold is not None, "no HOLD for stale odometry"
    assert hold[0] - onset < ODOMETRY_MAX_AGE + 0.15, f"HOLD {hold[0] - onset:.3f} s after the onset"
    assert "passive" not in watch.states(onset)
    times = hover_times(wire, watch, onset)
    assert times["hover_setpoint"] is not None and times["hover_setpoint"] < ODOMETRY_MAX_AGE + 0.15
    # Moving again only after the odometry came back and the hold-off passed.
    moving = wire.moving(since=onset)
    resumed = next((s for s, _, _ in moving if s > onset + ODOMETRY_MAX_AGE + SEND_SLACK), None)
    assert resumed is not None, "the daemon never resumed after the odometry came back"
    assert resumed - over >= HOLDOFF - 0.02, f"moved {resumed - over:.3f} s after the odometry came back"
    truth = vehicle.state()
    assert truth["position"][2] > 0.5 and not truth["on_ground"]
    report(f"odometry {mode} 2 s (ArduPilot)", daemon_hold=hold[0] - onset, **times,
           resumed_after_recovery=resumed - over)


def test_a_sustained_delay_is_not_taken_for_fresh_odometry(hil, proxied):
    """700 ms more latency both ways (a congested radio link) for 12 s: the odometry is 700 ms old all
    along, so the daemon must hold for all of it and send no moving command."""
    vehicle, proxy, daemon, watch = fly(hil, proxied, "ardupilot")
    onset = time.monotonic()
    proxy.set("both", delay_ms=700)
    watch.run(12.0)
    end = time.monotonic()
    proxy.clear()
    wire = Wire(proxy)
    stale = wire.stale_moving(since=onset + 1.0, until=end)  # 1 s: what was in flight at the onset
    resumed = watch.first(onset + 1.0, lambda s: s[1]["state"] == "engaged")
    report("sustained delay 700 ms (ArduPilot)", stale_moving_commands=len(stale),
           engaged_again_after=None if resumed is None else resumed[0] - onset,
           odometry_age_at_end=wire.odometry_age_at(end - 0.1))
    assert stale == [], f"{len(stale)} moving commands from odometry {max(a for _, a in stale):.2f} s old"
