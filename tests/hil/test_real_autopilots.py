"""The faults real autopilot software showed when the daemon flew it (ArduCopter SITL, PX4 SIH), each
reproduced by the simulated vehicles and flown through `follower run`:

- a vehicle clock off-rate (PX4 SIH ran at 0.990-0.994 of the wall clock): the daemon must not go stale;
- the vehicle process stopped for 2 s and continued, its clock resuming from where it stood: the daemon
  must fly again within 2 s of the vehicle's return;
- PX4 with the offboard-loss action that lands without RC (COM_OBL_RC_ACT = 0): engage is refused;
- PX4 after a landing reports OFFBOARD while disarmed and refuses to arm: `takeoff` must still work.

As in test_vehicles.py, what happened is read from the vehicle's truth side channel and the daemon's
status, polled together.
"""

from __future__ import annotations

import signal
import time

import pytest

from follower.daemon.flightlog import read_flight
from tests.hil.conftest import VEHICLE_SETUP, wait_for
from tests.hil.test_vehicles import take_off_and_engage

pytestmark = pytest.mark.slow

HOLDOFF = 0.5  # s: supervisor.holdoff_ms (default)


def watch(daemon, vehicle, seconds: float, until=None) -> list[tuple[float, dict, dict]]:
    """(our time, status, truth) at about 10 Hz for `seconds`, or until `until(status, truth)` holds."""
    samples, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        samples.append((time.monotonic(), daemon.status(), vehicle.state()))
        if until is not None and until(samples[-1][1], samples[-1][2]):
            break
        time.sleep(0.1)
    return samples


def stale_odometry(samples) -> list[str]:
    return sorted({r for _, s, _ in samples for r in [s["reason"]] if "odometry" in r and "old" in r})


def test_an_off_rate_vehicle_clock_never_makes_the_odometry_stale(hil):
    # 0.98: three times PX4 SIH's worst, so that 32 s show what 1.6 minutes at 0.994 would; the old
    # one-way mapping went stale after about 25 s of this (83 s at 0.994).
    vehicle = hil.vehicle("px4", setup=(*VEHICLE_SETUP["px4"], "--clock-rate", "0.98"))
    daemon = hil.daemon(vehicle, policy="a2")
    take_off_and_engage(vehicle, daemon)
    samples = watch(daemon, vehicle, 32.0)
    assert stale_odometry(samples) == [], stale_odometry(samples)
    engaged = sum(s["state"] == "engaged" for _, s, _ in samples) / len(samples)
    assert engaged > 0.9, sorted({s["reason"] for _, s, _ in samples if s["state"] != "engaged"})
    timing = samples[-1][1]["link"]["vehicle_time"]
    assert timing["source"] == "timesync" and timing["rate"] == pytest.approx(0.98, abs=0.002)


@pytest.mark.parametrize("protocol", ["ardupilot", "px4"])
def test_after_a_2s_stop_of_the_vehicle_process_the_daemon_flies_again_within_2s_of_its_return(hil, protocol):
    vehicle = hil.vehicle(protocol, user="still")
    daemon = hil.daemon(vehicle, policy="a2")
    take_off_and_engage(vehicle, daemon)
    watch(daemon, vehicle, 3.0)
    vehicle.process.signal(signal.SIGSTOP)
    stopped = time.monotonic()
    time.sleep(2.0)
    vehicle.process.signal(signal.SIGCONT)
    back = time.monotonic()
    samples = watch(daemon, vehicle, 6.0, until=lambda s, t: time.monotonic() > back + HOLDOFF
                    and s["state"] == "engaged")
    t, status, truth = samples[-1]
    assert status["state"] == "engaged", (status["state"], status["reason"], status["faults"])
    assert t - back < 2.0 + HOLDOFF, f"engaged again {t - back:.2f} s after the vehicle's return"
    assert truth["stalled"] > 1.8  # its clock stood still meanwhile, as a simulator in lockstep's does
    held = [s for ts, s, _ in samples if s["state"] == "hold"]
    assert held, "the daemon never held while the vehicle was stopped"
    assert truth["position"][2] > 0.5 and not truth["on_ground"]
    mode = {"ardupilot": "GUIDED_NOGPS", "px4": "OFFBOARD"}[protocol]
    assert truth["mode"] == mode  # its own timeouts did not run while it stood still
    print(f"\nSTALL {protocol}: stopped {back - stopped:.2f} s, engaged again {t - back:.2f} s after")


def test_px4_engage_is_refused_while_its_offboard_loss_action_would_land_it(hil):
    vehicle = hil.vehicle("px4", setup=())  # COM_OBL_RC_ACT = 0, PX4's own default, and no RC
    daemon = hil.daemon(vehicle, policy="a2")
    wait_for(lambda: ((daemon.status()["link"] or {}).get("failsafe_params") or {}).get("COM_OBL_RC_ACT") is not None,
             20, "the failsafe parameters to be read")
    assert daemon.vehicle("takeoff")["ok"]
    wait_for(lambda: vehicle.state()["position"][2] > 0.8, 30, "the vehicle to take off")
    wait_for(lambda: daemon.vehicle("guided")["ok"], 15, "guided")
    wait_for(lambda: (daemon.status()["link"] or {}).get("accepts_commands"), 15, "OFFBOARD")
    time.sleep(1.0)
    reply = daemon.request("engage")
    assert not reply["ok"] and "COM_OBL_RC_ACT = 0" in reply["message"] and "set 5 (Hold)" in reply["message"], reply
    status = daemon.status()
    assert status["state"] == "hold" or status["state"] == "passive"
    assert "link_loss_hazard" in status["faults"] and status["link"]["link_loss_hazard"]


def test_px4_lands_from_the_console_and_takes_off_again(hil):
    vehicle = hil.vehicle("px4", user="still")
    daemon = hil.daemon(vehicle, policy="a2")
    take_off_and_engage(vehicle, daemon)
    assert daemon.request("land")["ok"]
    # PX4 lands, disarms, and reports OFFBOARD while disarmed: it refuses to arm there.
    wait_for(lambda: (t := vehicle.state())["landed_in_offboard"] and not t["armed"] and t["mode"] == "OFFBOARD", 30,
             "PX4 landed and disarmed in OFFBOARD")
    reply = daemon.vehicle("guided")
    assert not reply["ok"] and "take off first" in reply["message"]
    reply = daemon.vehicle("takeoff")
    assert reply["ok"] and "switch to LOITER" in reply["message"], reply
    # Status is as of the last tick: until one has run, its action can still be the landing, long done.
    link = wait_for(lambda: (s := daemon.status()["link"])["action"] and s["action"]["message"].startswith("takeoff")
                    and s["action"]["state"] != "running" and s, 30, "the take-off to end")
    assert link["action"]["state"] == "done", link["action"]
    assert vehicle.state()["position"][2] > 1.0
    wait_for(lambda: daemon.vehicle("guided")["ok"], 15, "guided again")
    wait_for(lambda: daemon.status()["link"]["accepts_commands"], 15, "OFFBOARD again")
    wait_for(lambda: daemon.request("engage")["ok"], 15, "engage")
    wait_for(lambda: daemon.status()["state"] == "engaged", 5, "the daemon to engage")

    # What the vehicle said, and its battery, are in status and in the flight log.
    link = daemon.status()["link"]
    assert link["battery"]["remaining_pct"] == 95.0 and link["battery"]["voltage_v"] == 16.2
    assert any(m["text"] == "Disarming: landed" for m in link["messages"]), link["messages"]
    daemon.process.stop()
    ticks = [m for log in (daemon.config.parent / "flights").glob("*.mcap")
             for topic, _, m in read_flight(log, decode_frames=False) if topic == "/tick"]
    said = [text for t in ticks for text in t["vehicle_says"]]
    assert "INFO: Disarming: landed" in said and ticks[-1]["battery_pct"] == 95.0, said
    from mcap.reader import make_reader

    with open(next((daemon.config.parent / "flights").glob("*.mcap")), "rb") as f:
        records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert records["vehicle_firmware"] == {"firmware": "PX4 1.16.0"}, records.keys()
