"""follower.links.base: what every vehicle link shares. The dead-man fires on the clock the link is
given (a virtual one here: no sleeping, times to the millisecond) for a bare link and for each real
adapter, fed bytes directly; an operator action that is not one is refused by the base before the
adapter sees it; a command that is no valid Control reaches the adapter as None."""

from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from follower.core.io import VEHICLE_ACTIONS, Connection, LinkHealth
from follower.core.types import HOVER, Control
from follower.links.base import Counters, Deadman, LinkBase
from follower.links.bebop.codec import ArNetwork, CommandReceived
from follower.links.bebop.link import BebopLink
from follower.links.mavlink.codec import mavlink
from follower.links.mavlink.link import MavlinkLink


class VirtualClock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def now(self) -> float:
        return self.t


class Toy(LinkBase):
    """The smallest link: it records what the base hands it and hovers whenever the dead-man asks."""

    NAME = "toy"
    COUNTERS = ("sent",)
    HOVER_PERIOD = 0.05
    UNSUPPORTED = {"emergency": "the toy has no emergency stop"}
    NOTHING_TO_DO = {"guided": "the toy is always guided"}

    def __init__(self, clock, deadman_ms: float = 500.0):
        super().__init__(SimpleNamespace(deadman_ms=deadman_ms), clock)
        self.controls, self.acts, self.hovers, self.flying = [], [], [], True

    async def run(self) -> None:
        self._start_watching()

    def latest(self):
        return None

    def health(self, now: float) -> LinkHealth:
        return LinkHealth(Connection.CONNECTED, now, detail={"deadman": self.deadman.engaged, **self.counts.as_dict()})

    def hover(self, now: float) -> None:
        self.deadman.commanded(now)

    def land(self, now: float) -> None:
        pass

    def _send(self, control, now: float) -> None:
        self.controls.append(control)
        self.counts.add("sent")
        self.deadman.commanded(now)

    def _act(self, action: str, now: float) -> tuple[bool, str]:
        self.acts.append(action)
        return True, f"{action} started"

    def _deadman_may_hover(self, now: float) -> bool:
        return self.flying

    def _deadman_hover(self, now: float) -> bool:
        self.hovers.append(now)
        return True


# -- operator actions --------------------------------------------------------------------------


@pytest.mark.parametrize("action", ["fly", "ARM", "", None, 1, ["arm"], np.array(["arm"])])
def test_an_action_that_is_not_one_is_refused_by_the_base_naming_the_actions(action):
    link = Toy(VirtualClock())
    ok, message = link.vehicle(action, 0.0)
    assert not ok and message == f"unknown action {action!r}: one of {', '.join(VEHICLE_ACTIONS)}"
    assert link.acts == []  # the adapter never saw it


def test_the_base_answers_for_the_actions_a_vehicle_lacks_or_needs_not_and_passes_on_the_rest():
    link = Toy(VirtualClock())
    assert link.vehicle("emergency", 0.0) == (False, "the toy has no emergency stop")
    assert link.vehicle("guided", 0.0) == (True, "the toy is always guided")
    assert link.vehicle("takeoff", 0.0) == (True, "takeoff started") and link.acts == ["takeoff"]


def test_each_real_link_refuses_an_unknown_action_in_the_same_words():
    mav = MavlinkLink(_mavlink_config(), VirtualClock())
    bebop = BebopLink(_bebop_config(), VirtualClock())
    for link in (mav, bebop):
        assert link.vehicle("fly", 0.0) == (False, f"unknown action 'fly': one of {', '.join(VEHICLE_ACTIONS)}")
    assert mav.vehicle("emergency", 0.0)[0] is False and "RC kill switch" in mav.vehicle("emergency", 0.0)[1]
    assert bebop.vehicle("arm", 0.0)[0] is False and bebop.vehicle("guided", 0.0)[0] is True


# -- the typed command -------------------------------------------------------------------------


def test_send_converts_the_array_form_once_and_passes_an_invalid_one_on_as_none():
    link = Toy(VirtualClock())
    link.send(Control(1.0, 0.0, 0.0, 0.0), 0.0)
    link.send(np.array([0.5, -0.5, 0.25, 0.1]), 0.0)
    link.send([np.nan, 0.0, 0.0, 0.0], 0.0)
    link.send([1.0, 2.0, 3.0], 0.0)
    link.send("four numbers", 0.0)
    assert link.controls == [Control(1.0, 0.0, 0.0, 0.0), Control(0.5, -0.5, 0.25, 0.1), None, None, None]


@pytest.mark.parametrize("values, words", [
    ((math.nan, 0, 0, 0), "Control.ax_mps2 must be finite"),
    ((0, math.inf, 0, 0), "Control.ay_mps2 must be finite"),
    ((0, 0, -math.inf, 0), "Control.vz_mps must be finite"),
    ((0, 0, 0, 10 ** 400), "Control.wz_radps must be finite"),
])
def test_a_control_refuses_what_is_not_finite_when_built_naming_the_field_and_its_unit(values, words):
    with pytest.raises(ValueError, match=words):
        Control(*values)


def test_a_control_refuses_values_that_carry_units_or_are_not_numbers():
    class Quantity:  # what pint or astropy hands out: a magnitude with units attached
        units = "degree / second"

    with pytest.raises(TypeError, match=r"Control.wz_radps must be a plain number in rad/s, not a quantity in degree / second"):
        Control(0.0, 0.0, 0.0, Quantity())
    for bad in ("1.0", True, None, [1.0]):
        with pytest.raises(TypeError, match="Control.ax_mps2 must be a plain number in m/s\\^2"):
            Control(bad, 0.0, 0.0, 0.0)


def test_converting_to_a_control_refuses_the_wrong_shape_and_the_wrong_units():
    with pytest.raises(ValueError, match=r"\(ax, ay, vz, wz\) in m/s\^2, m/s\^2, m/s, rad/s: 4 numbers, not an array "
                                         r"of shape \(3,\)"):
        Control.from_array([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="vz_mps must be finite"):
        Control.from_array([0.0, 0.0, np.nan, 0.0])
    fields = {"ax_mps2": 1.0, "ay_mps2": 0.0, "vz_mps": 0.5, "wz_radps": 0.1}
    assert Control.from_dict(fields) == Control(1.0, 0.0, 0.5, 0.1) and Control.from_dict(fields).as_dict() == fields
    with pytest.raises(ValueError, match=r"not 'wz_dps' \(convert it to wz_radps\); missing wz_radps"):
        Control.from_dict({**{k: v for k, v in fields.items() if k != "wz_radps"}, "wz_dps": 5.7})
    with pytest.raises(ValueError, match=r"not 'ax' \(convert it to ax_mps2\)"):
        Control.from_dict({**fields, "ax": 1.0})


def test_a_control_is_frozen_and_its_array_form_is_the_canonical_order():
    control = Control(1, 2, 3, 4)
    assert isinstance(control.ax_mps2, float) and control.as_array().tolist() == [1.0, 2.0, 3.0, 4.0]
    assert np.asarray(control).tolist() == [1.0, 2.0, 3.0, 4.0] and HOVER.is_hover
    with pytest.raises(AttributeError):
        control.ax_mps2 = 0.0


# -- the dead-man on a virtual clock -----------------------------------------------------------


def test_the_deadman_fires_after_the_timeout_and_hovers_at_its_period_until_commands_resume():
    clock = VirtualClock(0.0)
    link = Toy(clock)
    link.send(Control(1.0, 0.0, 0.0, 0.0), 0.0)
    for t in (0.1, 0.3, 0.499):
        link.watch(t)
    assert link.hovers == [] and not link.deadman.engaged
    for t in (0.5, 0.52, 0.56, 0.58, 0.62):
        link.watch(t)
    assert link.hovers == [0.5, 0.56, 0.62]  # at most one each HOVER_PERIOD (50 ms)
    assert link.health(0.62).detail == {"deadman": True, "sent": 1, "deadman_hovers": 3, "deadman_engaged": 1}
    link.send(Control(0.0, 0.0, 0.0, 0.0), 0.63)
    link.watch(0.64)
    assert not link.deadman.engaged and link.hovers == [0.5, 0.56, 0.62]
    link.watch(1.2)  # silent again: it takes over a second time
    assert link.hovers[-1] == 1.2 and link.counts["deadman_engaged"] == 2


def test_the_deadman_stays_out_while_the_vehicle_would_not_fly_on():
    link = Toy(VirtualClock(0.0))
    link.flying = False
    link.watch(10.0)
    assert link.hovers == [] and link.counts["deadman_engaged"] == 0


def test_the_deadman_thread_reads_the_injected_clock_and_nothing_else():
    clock = VirtualClock(5000.0)  # far from any wall or monotonic clock
    link = Toy(clock)
    link.send(Control(0.0, 0.0, 0.0, 0.0), 5000.0)
    clock.t = 5000.5
    link._start_watching()
    try:
        deadline = time.monotonic() + 5.0
        while not link.hovers and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        link.close()
    assert link.hovers and set(link.hovers) == {5000.5}
    assert not any(t.name == "toy-deadman" for t in threading.enumerate())  # close() ended it


def test_the_deadman_thread_outlives_a_bug_in_the_adapter(caplog):
    link = Toy(VirtualClock(0.0))
    calls = []

    def broken(now):
        calls.append(now)
        raise RuntimeError("a bug")

    link._on_watch = broken
    link._start_watching()
    try:
        deadline = time.monotonic() + 5.0
        while len(calls) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        link.close()
    assert len(calls) >= 3 and "toy dead-man thread" in caplog.text


def test_counters_are_declared_up_front():
    counts = Counters(("a", "b"))
    assert counts.add("a") == 1 and counts.add("a", 2) == 3 and counts.as_dict() == {"a": 3, "b": 0}
    with pytest.raises(KeyError):
        counts.add("typo")


def test_a_bare_deadman_counts_from_the_last_command():
    d = Deadman(0.2, 0.0)
    assert d.step(0.0, True) == (True, True)  # never commanded: silent since forever
    d.commanded(1.0)
    assert d.step(1.1, True) == (False, False) and not d.engaged
    assert d.step(1.25, True) == (True, True) and d.step(1.3, True) == (True, False)
    assert d.step(1.35, False) == (False, False) and not d.engaged


# -- each adapter's dead-man on a virtual clock, fed bytes directly ----------------------------


def _mavlink_config():
    from follower.config import MavlinkLink as MavlinkConfig

    return MavlinkConfig(kind="mavlink", address="udpin:127.0.0.1:14550", autopilot="px4")  # never bound here


def _bebop_config(**changes):
    from follower.config import BebopLink as BebopConfig

    return BebopConfig(kind="bebop", host="127.0.0.1", discovery_port=1, d2c_port=1, **changes)


def _px4_in_offboard(clock):
    """A PX4 link (not run) that has heard a flying, armed PX4 in OFFBOARD; what it writes is kept."""
    from follower.links.mavlink.codec import Codec, mavutil

    link = MavlinkLink(_mavlink_config(), clock)
    written = []
    link._transport.write = written.append
    far = Codec(1, 1)
    _, main, sub = mavutil.px4_map["OFFBOARD"]
    armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    for message in (
        mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, armed,
                                          (main << 16) | (sub << 24), mavlink.MAV_STATE_ACTIVE, 3),
        mavlink.MAVLink_extended_sys_state_message(0, mavlink.MAV_LANDED_STATE_IN_AIR),
        mavlink.MAVLink_attitude_message(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        mavlink.MAVLink_local_position_ned_message(1000, 0.0, 0.0, -1.5, 0.0, 0.0, 0.0),
    ):
        link._on_bytes(far.encode(message), True)
    return link, written


def _setpoints(written: list[bytes]) -> list:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    return [m for data in written for m in parser.parse_buffer(data) or []
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


def test_the_mavlink_deadman_fires_on_the_virtual_clock():
    clock = VirtualClock(100.0)
    link, written = _px4_in_offboard(clock)
    assert link.health(100.0).accepts_commands, link.health(100.0).reason
    sent = link.send(Control(1.0, 0.0, 0.0, 0.0), 100.0)
    assert sent["type"] == "SET_POSITION_TARGET_LOCAL_NED" and sent["afx"] == pytest.approx(1.0)
    written.clear()
    link.watch(100.499)  # deadman_ms = 500
    assert _setpoints(written) == [] and not link.health(100.499).detail["deadman"]
    for t in (100.5, 100.55, 100.6):
        link.watch(t)
    hovers = _setpoints(written)
    assert len(hovers) == 3  # one per look (20 Hz in the thread)
    assert all((m.vx, m.vy, m.vz, m.afx, m.afy, m.yaw_rate) == (0.0,) * 6 for m in hovers)
    assert [m.time_boot_ms for m in hovers] == [int(t * 1000.0) for t in (100.5, 100.55, 100.6)]  # virtual times
    detail = link.health(100.6).detail
    assert detail["deadman"] and (detail["deadman_hovers"], detail["deadman_engaged"]) == (3, 1)
    link.send(Control(0.0, 0.0, 0.0, 0.0), 100.65)
    written.clear()
    link.watch(100.7)
    assert _setpoints(written) == [] and not link.health(100.7).detail["deadman"]


def test_the_mavlink_deadman_stays_out_while_an_action_streams_its_own_setpoints():
    clock = VirtualClock(100.0)
    link, written = _px4_in_offboard(clock)
    link._sequence = SimpleNamespace(streaming=True, running=True)
    link.watch(200.0)
    assert _setpoints(written) == [] and link.counts["deadman_engaged"] == 0


class _Wire:
    """Stands in for the Bebop link's UDP socket: keeps every datagram it is asked to send."""

    def __init__(self):
        self.datagrams = []

    def sendto(self, data: bytes, address) -> None:
        self.datagrams.append(data)

    def pcmds(self) -> list[dict]:
        drone = ArNetwork("device")
        events = [e for data in self.datagrams for e in drone.feed(data, 0.0)]
        self.datagrams.clear()
        return [e.command.args for e in events
                if isinstance(e, CommandReceived) and e.command.name == "ardrone3.Piloting.PCMD"]


def test_the_bebop_deadman_fires_on_the_virtual_clock():
    clock = VirtualClock(100.0)
    link = BebopLink(_bebop_config(), clock)  # deadman_ms = 150
    wire = _Wire()
    link._net, link._sock, link._drone = ArNetwork("controller"), wire, ("127.0.0.1", 1)
    link.flying_state = "hovering"
    link.max_tilt, link.max_rotation_speed, link.max_vertical_speed = math.radians(20.0), math.radians(100.0), 1.0
    link.send(Control(1.0, 0.0, 0.0, 0.0), 100.0)
    (moving,) = wire.pcmds()
    assert moving["flag"] == 1 and moving["pitch"] > 0
    link.watch(100.149)
    assert wire.pcmds() == []
    for t in (100.15, 100.17, 100.21, 100.23, 100.27):
        clock.t = t
        link.watch(t)
    hovers = wire.pcmds()
    assert len(hovers) == 3 and all(p["flag"] == 0 and p["pitch"] == 0 for p in hovers)  # every 50 ms at most
    assert [p["timestampAndSeqNum"] & 0xFFFFFF for p in hovers] == [int(t * 1000.0) & 0xFFFFFF
                                                                    for t in (100.15, 100.21, 100.27)]
    detail = link.health(100.27).detail
    assert detail["deadman"] and (detail["deadman_pcmd"], detail["deadman_engaged"], detail["pcmd"]) == (3, 1, 1)
    clock.t = 100.3
    link.hover(100.3)  # the daemon hovers: it meant to stop, and the dead-man stays silent
    assert [p["flag"] for p in wire.pcmds()] == [0]
    link.watch(101.0)
    assert wire.pcmds() == [] and not link.health(101.0).detail["deadman"]
