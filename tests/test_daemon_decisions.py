"""The tick carries out the supervisor's decisions, and the flight log and status say what they were: a
land in PASSIVE is a logged transition, the frame verdict's reason reaches status and the log, and a
fence's hover is told from a policy's zero. On the simulated world and a virtual clock."""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest

from follower.config import parse_config
from follower.daemon.flightlog import TICK, TRANSITION, FlightLog, read_flight
from follower.daemon.runtime import Daemon
from follower.policy.base import Outputs
from follower.sim.render import Renderer
from tests.simflight import TruePosePolicy, make_flight


@pytest.fixture(scope="module")
def renderer():
    r = Renderer()
    yield r
    r.close()


class ZeroPolicy(TruePosePolicy):
    """Commands exactly zero: a hover of the policy's own."""

    def infer(self, images, odom):
        return Outputs(np.zeros((len(images), 4)))


def build(renderer, tmp_path, policy=TruePosePolicy):
    flight, clock, camera, link = make_flight(renderer, 0)
    config = parse_config({"daemon": {"inference_deadline_ms": 1000}, "policies": {"load": ["p"], "active": "p"}})
    records = []
    log = FlightLog(tmp_path / "f.mcap", frames=False)
    daemon = Daemon(config, camera, link, {"p": policy(flight, "p")}, clock, flight_log=log, on_tick=records.append)
    return daemon, flight, records, tmp_path / "f.mcap"


def logged(path, topic):
    return [m for t, _, m in read_flight(path, decode_frames=False) if t == topic]


def test_land_in_passive_goes_through_the_supervisor_and_is_logged(renderer, tmp_path):
    daemon, flight, records, path = build(renderer, tmp_path)
    lands = []
    real_land = daemon.link.land
    daemon.link.land = lambda now: (lands.append(now), real_land(now))
    replies = []
    asyncio.run(daemon.fly(8.0, [(0.5, lambda: replies.append(daemon.request("land")))]))
    assert replies == [(True, "passive: asking the vehicle to land itself")]
    assert len(lands) == 1 and flight.landed  # asked once, on the next tick; the vehicle landed itself
    states = [r.state for r in records]
    assert states[0] == "passive" and "landing" in states and states[-1] == "passive"
    assert all(r.command is None and r.command_source in ("nothing", "land") for r in records)  # never flown
    transitions = logged(path, TRANSITION)
    assert [(t["source"], t["target"], t["event"]) for t in transitions] == [("passive", "landing", "land"),
                                                                            ("landing", "passive", "landed")]
    assert "passive" in transitions[0]["reason"]


def test_land_in_passive_on_the_ground_is_refused(renderer, tmp_path):
    daemon, flight, records, path = build(renderer, tmp_path)
    flight.drone.state.position[2] = 0.0
    flight.landing = True  # on the ground, as a vehicle before take-off
    replies = []
    asyncio.run(daemon.fly(1.0, [(0.5, lambda: replies.append(daemon.request("land")))]))
    assert replies[0][0] is False and "nothing to land" in replies[0][1]
    assert {r.state for r in records} == {"passive"} and logged(path, TRANSITION) == []


class GreyCamera:
    """The simulated camera, its pictures one flat grey while `on` (a decoder that lost the stream)."""

    def __init__(self, camera):
        self.camera, self.on = camera, False

    def __getattr__(self, name):
        return getattr(self.camera, name)

    def latest(self):
        frame = self.camera.latest()
        if self.on and frame is not None:
            return dataclasses.replace(frame, image=np.full_like(frame.image, 128))
        return frame


def test_the_frame_verdicts_reason_reaches_status_and_the_flight_log(renderer, tmp_path):
    daemon, flight, records, path = build(renderer, tmp_path)
    daemon.camera = camera = GreyCamera(daemon.camera)
    during = {}
    script = [(0.2, "engage"), (1.0, lambda: setattr(camera, "on", True)),
              (1.5, lambda: during.update(daemon.status())), (2.0, lambda: setattr(camera, "on", False))]
    asyncio.run(daemon.fly(3.0, script))
    assert during["state"] == "hold" and during["faults"] == ["frame_corrupt"]
    assert "one flat colour" in during["frame_reason"] and "one flat colour" in during["reason"]
    assert during["command_source"] == "hold"
    ticks = logged(path, TICK)
    grey = [t for t in ticks if t["frame_reason"] is not None]
    assert grey and all("one flat colour" in t["frame_reason"] and t["state"] == "hold" for t in grey)
    assert ticks[-1]["frame_reason"] is None and ticks[-1]["state"] == "engaged"
    assert daemon.status()["frame_reason"] is None


class NoVelocityLink:
    """The simulated link, its odometry without the world velocity while `on` (the fence then cannot
    brake, and hovers)."""

    def __init__(self, link):
        self.link, self.on = link, False

    def __getattr__(self, name):
        return getattr(self.link, name)

    def latest(self):
        sample = self.link.latest()
        if self.on and sample is not None:
            return dataclasses.replace(sample, odometry=dataclasses.replace(sample.odometry, velocity_world=None))
        return sample


def test_the_flight_log_tells_a_fence_hover_from_a_policys_zero(renderer, tmp_path):
    daemon, flight, records, path = build(renderer, tmp_path, ZeroPolicy)
    daemon.link = link = NoVelocityLink(daemon.link)
    script = [(0.2, "engage"), (1.5, lambda: setattr(link, "on", True)), (2.5, lambda: setattr(link, "on", False))]
    asyncio.run(daemon.fly(3.5, script))
    ticks = logged(path, TICK)
    engaged = [t for t in ticks if t["state"] == "engaged"]
    assert engaged and all(t["command"] == [0.0, 0.0, 0.0, 0.0] and t["raw"] == [0.0, 0.0, 0.0, 0.0] for t in engaged)
    sources = [t["command_source"] for t in engaged]
    assert "policy" in sources and "fence_hover" in sources and set(sources) == {"policy", "fence_hover"}
    first = sources.index("fence_hover")
    assert sources[:first] == ["policy"] * first and sources[-1] == "policy"
    assert {t["command_source"] for t in ticks if t["state"] == "passive"} == {"nothing"}
    assert {t["command_source"] for t in ticks if t["state"] == "hold"} <= {"hold"}
