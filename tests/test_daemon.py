"""The tick loop against the simulated world, on a virtual clock."""

import asyncio
import gc
import threading

import numpy as np
import pytest

from follower.config import parse_config
from follower.daemon.runtime import FRAME_WATCHDOG_PERIODS, RATE_SLACK, Daemon
from follower.sim.devices import SimCamera
from follower.sim.render import Renderer
from tests.simflight import NanPolicy, ResetCountingPolicy, SlowPolicy, TruePosePolicy, make_flight


@pytest.fixture(scope="module")
def renderer():
    r = Renderer()
    yield r
    r.close()


def build(renderer, policies=None, config=None, seed=0):
    flight, clock, camera, link = make_flight(renderer, seed)
    policies = policies or {"truth": TruePosePolicy(flight)}
    # A generous inference deadline: these tests are about the tick, not about how loaded the CI machine is.
    config = config or parse_config(
        {"daemon": {"inference_deadline_ms": 1000}, "policies": {"load": list(policies), "active": next(iter(policies))}}
    )
    records = []
    daemon = Daemon(config, camera, link, policies, clock, on_tick=records.append)
    return daemon, flight, clock, link, records


async def fly(daemon, clock, seconds, script=()):
    """Run the daemon for `seconds`, applying (time, callable) operator actions on the way."""
    await daemon.fly(seconds, script)


def test_starts_passive_and_sends_nothing(renderer):
    daemon, flight, clock, link, records = build(renderer)
    asyncio.run(fly(daemon, clock, 2.0))
    assert len(records) == 60
    assert {r.state for r in records} == {"passive"}
    assert link.sent == 0 and all(r.command is None for r in records)


def test_engaged_flies_every_tick_on_time_and_holds_the_user(renderer):
    daemon, flight, clock, link, records = build(renderer)
    asyncio.run(fly(daemon, clock, 12.0, [(0.5, lambda: daemon.request("engage"))]))
    engaged = [r for r in records if r.state == "engaged"]
    assert len(records) == 360 and daemon.stats.deadline_misses == 0
    assert len(engaged) >= 330  # engage at 0.5 s plus the hold-off
    times = np.array([r.time for r in records])
    np.testing.assert_allclose(np.diff(times), 1 / 30, atol=1e-9)  # absolute deadlines: no drift
    assert all(r.command is not None and r.output == "policy" for r in engaged)
    pose = flight.truth()
    assert abs(np.hypot(pose[0], pose[1]) - 1.5) < 0.3 and abs(np.arctan2(pose[1], pose[0])) < 0.3


def test_switching_policies_mid_flight_loses_no_tick(renderer):
    daemon, flight, clock, link, records = build(renderer)
    other = TruePosePolicy(flight, name="other")
    daemon.policies["other"] = other
    script = [(0.2, lambda: daemon.request("engage")), (3.0, lambda: daemon.use("other")), (4.0, lambda: daemon.use("truth"))]
    asyncio.run(fly(daemon, clock, 5.0, script))
    assert [r.tick for r in records] == list(range(150))
    engaged = [r for r in records if r.state == "engaged"]
    assert all(r.command is not None for r in engaged)
    names = [r.policy for r in engaged]
    assert "other" in names and names[-1] == "truth"
    switch = names.index("other")
    assert engaged[switch].time - engaged[switch - 1].time == pytest.approx(1 / 30)
    assert daemon.use("nope")[0] is False and daemon.active == "truth"


def test_a_policy_forgets_its_last_flight_when_engaged_or_switched_to(renderer):
    daemon, flight, clock, link, records = build(renderer)
    truth = daemon.policies["truth"] = ResetCountingPolicy(flight, name="truth")
    other = daemon.policies["other"] = ResetCountingPolicy(flight, name="other")
    script = [(0.2, lambda: daemon.request("engage")), (1.0, lambda: daemon.use("other")),
              (1.5, lambda: daemon.use("other")), (2.0, lambda: daemon.use("truth"))]
    asyncio.run(fly(daemon, clock, 3.0, script))
    assert truth.resets == 2 and other.resets == 1  # at engaging and at each switch; not when asked again
    assert records[-1].state == "engaged" and records[-1].policy == "truth"


def test_nan_output_holds_and_latches_after_repeats(renderer):
    daemon, flight, clock, link, records = build(renderer)
    daemon.policies["nan"] = NanPolicy(flight, "nan")
    script = [(0.2, lambda: daemon.request("engage")), (2.0, lambda: daemon.use("nan")), (2.5, lambda: daemon.use("truth"))]
    asyncio.run(fly(daemon, clock, 5.0, script))
    during = [r for r in records if 2.05 < r.time - records[0].time < 2.45]
    assert all(r.state == "hold" and r.command == [0.0, 0.0, 0.0, 0.0] for r in during)
    assert "output_nonfinite" in during[0].faults
    # Back on a good policy it stays in HOLD: repeated NaN latched, an operator must engage again.
    assert records[-1].state == "hold" and "operator" in records[-1].reason


def test_late_inference_sends_hover(renderer, caplog):
    config = parse_config({"daemon": {"inference_deadline_ms": 25}, "policies": {"load": ["truth"], "active": "truth"}})
    daemon, flight, clock, link, records = build(renderer, config=config)
    daemon.policies["slow"] = SlowPolicy(flight, 0.06, "slow")  # deadline is 25 ms
    script = [(0.2, lambda: daemon.request("engage")), (1.5, lambda: daemon.use("slow"))]
    asyncio.run(fly(daemon, clock, 2.0, script))
    slow = [r for r in records if r.policy == "slow"]
    assert slow and all(r.command in (None, [0.0, 0.0, 0.0, 0.0]) for r in slow)
    assert any("output_late" in r.faults for r in slow)
    assert daemon.stats.late_inferences >= len(slow) - 1
    # The journal says how long a late step took and that it was not computing (SlowPolicy sleeps).
    late = [r.getMessage() for r in caplog.records if "late step" in r.getMessage()]
    assert late and late[0].startswith("late step 1 of policy slow:") and "(deadline 25 ms)" in late[0]
    assert float(late[0].split("ms), ")[1].split(" ms of it computing")[0]) < 10.0
    # On time, each record has the step's wall time and the inference thread's CPU time for it.
    timed = [r for r in records if r.policy == "truth" and r.inference_ms is not None]
    assert timed and all(0.0 <= r.inference_cpu_ms <= r.inference_ms + 1.0 for r in timed)


def test_frozen_camera_holds_then_resumes_after_holdoff(renderer):
    daemon, flight, clock, link, records = build(renderer)
    camera = daemon.camera
    frozen = {"on": False, "frame": None}
    real_latest = camera.latest

    class FrozenCamera:
        """The same simulated camera, but its stream can stall (as a frozen RTSP server does)."""

        def run(self):
            return camera.run()

        def latest(self):
            if frozen["on"]:
                return frozen["frame"]
            frozen["frame"] = real_latest()
            return frozen["frame"]

        def health(self, now):
            return camera.health(now)

        def close(self):
            camera.close()

    daemon.camera = FrozenCamera()
    script = [(0.2, lambda: daemon.request("engage")), (2.0, lambda: frozen.update(on=True)),
              (3.0, lambda: frozen.update(on=False))]
    asyncio.run(fly(daemon, clock, 5.0, script))
    t0 = records[0].time
    stale = [r for r in records if 2.3 < r.time - t0 < 3.0]
    assert stale and all(r.state == "hold" and "frame_stale" in r.faults for r in stale)
    assert records[-1].state == "engaged"  # fault gone for the hold-off: back on its own


def test_a_frame_of_the_wrong_size_is_a_fault_and_not_flown_on(renderer):
    """A source marks a frame whose picture had the wrong size (follower.video.stream); the daemon
    holds on it as on a corrupt frame, and flies again once good frames are back."""
    import dataclasses

    daemon, flight, clock, link, records = build(renderer)
    camera = daemon.camera
    wrong = {"on": False}

    class WrongSizeCamera:
        def run(self):
            return camera.run()

        def latest(self):
            frame = camera.latest()
            if wrong["on"] and frame is not None:
                return dataclasses.replace(frame, fault="picture 2x2 is below the minimum 108x60")
            return frame

        def health(self, now):
            return camera.health(now)

        def close(self):
            camera.close()

    daemon.camera = WrongSizeCamera()
    script = [(0.2, lambda: daemon.request("engage")), (1.0, lambda: wrong.update(on=True)),
              (2.0, lambda: wrong.update(on=False))]
    asyncio.run(fly(daemon, clock, 3.2, script))
    t0 = records[0].time
    during = [r for r in records if 1.05 < r.time - t0 < 2.0]
    assert during and all(r.state == "hold" and "frame_corrupt" in r.faults and r.output != "policy" for r in during)
    assert records[-1].state == "engaged"


def test_outside_margin_hovers_and_needs_operator(renderer):
    config = parse_config({"daemon": {"inference_deadline_ms": 1000}, "policies": {"load": ["truth"], "active": "truth"},
                           "fence": {"x": [-0.6, 0.6], "margin": 0.1}})
    daemon, flight, clock, link, records = build(renderer, config=config)
    position = flight.drone.state.position

    def push_out():  # as if a gust or a bad position estimate put the drone past the margin
        position[0] = -1.0

    def bring_back():
        position[0] = 0.0

    script = [(0.2, lambda: daemon.request("engage")), (2.0, push_out), (2.5, bring_back)]
    asyncio.run(fly(daemon, clock, 4.0, script))
    t0 = records[0].time
    before = [r for r in records if 1.0 < r.time - t0 < 2.0]
    outside = [r for r in records if 2.05 < r.time - t0 < 2.45]
    after = [r for r in records if r.time - t0 > 3.5]
    assert all(r.state == "engaged" for r in before)
    assert all(min(r.command) >= -1.0 for r in before)
    assert outside and all(r.state == "hold" and r.command == [0.0, 0.0, 0.0, 0.0] for r in outside)
    assert "outside_margin" in outside[0].faults
    # Inside again and fault-free, yet still holding: the latch waits for the operator, and status says so.
    assert after and all(r.state == "hold" and not r.faults for r in after)
    assert daemon.status()["latched"] is True and daemon.status()["resume_in"] is None
    assert daemon.request("engage")[0] is True


def test_set_controller_parameter_live(renderer):
    daemon, *_ = build(renderer)
    assert daemon.set_param("controller.distance", 2.0) == (True, "controller.distance = 2.0")
    assert daemon.controller.distance == 2.0
    ok, message = daemon.set_param("controller.distance", -1)
    assert not ok and "controller.distance" in message and daemon.controller.distance == 2.0
    assert daemon.set_param("fence.margin", 0)[0] is False


def test_a_scripted_operator_engages_and_actions_after_the_flight_are_dropped(renderer):
    daemon, flight, clock, link, records = build(renderer)
    late = []
    asyncio.run(daemon.fly(1.0, [(0.5, "engage"), (5.0, lambda: late.append("ran"))]))  # returns at 1 s
    assert records[14].state == "passive" and records[-1].state == "engaged" and late == []

    def broken():
        raise RuntimeError("the operator's own error")

    daemon, *_ = build(renderer)
    with pytest.raises(RuntimeError, match="operator's own error"):
        asyncio.run(daemon.fly(1.0, [(0.2, broken)]))


def test_a_garbage_collection_shows_in_the_next_tick_record(renderer):
    daemon, flight, clock, link, records = build(renderer)

    def collect():
        junk = [[] for _ in range(20000)]
        for a, b in zip(junk, junk[1:]):  # cycles, so that the collection has work to do
            a.append(b), b.append(a)
        del junk
        gc.collect(1)

    asyncio.run(fly(daemon, clock, 1.0, [(0.5, collect)]))
    # The tick that followed the action (at 0.5 s) saw a collection of generation 1 or more (the junk
    # may have set off an automatic one of generation 2 as well).
    around = [r for r in records if 0.5 <= r.time - records[0].time < 0.5 + 1.5 / 30]
    assert len(around) == 2
    assert any(r.gc_generation is not None and r.gc_generation >= 1 and r.gc_ms > 0.0 for r in around)
    assert all(r.gc_ms == 0.0 for r in records if r.gc_generation is None)
    assert daemon._collector._callback not in gc.callbacks  # removed when the flight ended


class ForgedOdometryLink:
    """The simulated link, its odometry forged to 40 m/s between two times and judged by
    follower.core.plausibility as the MAVLink link judges its own; send() and hover() say what went out."""

    def __init__(self, inner, start: float, end: float):
        from follower.core.plausibility import OdometryCheck

        self.inner, self.start, self.end = inner, start, end
        self.check = OdometryCheck()
        self.outgoing: list[dict] = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def latest(self):
        import dataclasses

        sample = self.inner.latest()
        if sample is None:
            return None
        odometry = sample.odometry
        if self.start <= sample.received < self.end:
            odometry = dataclasses.replace(odometry, vx=40.0, vy=0.0, velocity_world=(40.0, 0.0, 0.0))
        verdict = self.check.check(sample.time, odometry.position, odometry.velocity_world)
        return dataclasses.replace(sample, odometry=odometry, implausible=verdict)

    def send(self, command, now: float) -> dict:
        self.inner.send(command, now)
        self.outgoing.append({"type": "sim", "command": [float(v) for v in np.asarray(command)]})
        return self.outgoing[-1]

    def hover(self, now: float) -> dict:
        return self.send(np.zeros(4), now)


def test_implausible_odometry_holds_within_one_tick_and_the_log_has_what_was_sent(renderer):
    daemon, flight, clock, link, records = build(renderer)
    start = clock.now() + 2.0
    daemon.link = forged = ForgedOdometryLink(link, start, start + 0.2)
    asyncio.run(fly(daemon, clock, 3.5, [(0.5, lambda: daemon.request("engage"))]))
    forged_ticks = [r for r in records if start + 1 / 30 <= r.time < start + 0.2]
    assert forged_ticks and all(
        r.state == "hold" and r.output == "hover" and r.raw is None and "odometry_implausible" in r.faults
        and "40 m/s beyond 10" in r.reason for r in forged_ticks)
    faulted = [r for r in records if "odometry_implausible" in r.faults]
    assert faulted[0].time < start + 1 / 30 + 1e-9  # the first tick that sees the forged odometry hovers
    assert all(r.output == "hover" and r.raw is None for r in faulted)  # nothing computed from it
    assert any(r.state == "engaged" for r in records if r.time > start + 1.0)  # back once the odometry is
    flown = [r for r in records if r.command is not None]
    assert [r.sent for r in flown] == forged.outgoing[: len(flown)]  # the log has what the link sent
    assert all(r.sent is None for r in records if r.command is None)


def build_with_camera(renderer, camera_of):
    """build() with the camera replaced (camera_of(flight, clock)); records also get the frame each tick used."""
    daemon, flight, clock, link, records = build(renderer)
    daemon.camera = camera_of(flight, clock)
    frames = []
    daemon.on_tick = lambda r: (records.append(r), frames.append(daemon.last_frame))
    return daemon, flight, clock, link, records, frames


def test_each_new_frame_runs_the_tick_at_once(renderer):
    """A 25 fps camera: 25 ticks a second, each on a frame of its own the moment it arrived (not on a
    30 Hz clock of the daemon's own, where a frame waits up to a period for the next tick)."""
    daemon, flight, clock, link, records, frames = build_with_camera(renderer, lambda f, c: SimCamera(f, c, fps=25))
    asyncio.run(fly(daemon, clock, 2.0, [(0.2, lambda: daemon.request("engage"))]))
    assert len(records) == 50
    assert [f.seq for f in frames] == list(range(50))
    assert all(r.time == f.received and r.late_ms == 0.0 for r, f in zip(records, frames))
    assert records[-1].state == "engaged" and records[-1].output == "policy"


def test_a_camera_faster_than_the_rate_is_ticked_at_the_rate_on_its_newest_frames(renderer):
    daemon, flight, clock, link, records, frames = build_with_camera(renderer, lambda f, c: SimCamera(f, c, fps=60))
    asyncio.run(fly(daemon, clock, 2.0))
    assert len(records) == 60  # daemon.rate_hz, not 60
    assert np.diff([r.time for r in records]).min() >= (1 - RATE_SLACK) / 30 - 1e-9
    assert all(r.time == f.received for r, f in zip(records, frames))  # every other frame, at once


def test_a_camera_a_little_faster_than_the_rate_loses_a_frame_now_and_then_and_none_waits(renderer):
    """30.3 fps (a camera clock 1 % fast, as the simulated vehicles' 33 ms frames): waiting for the rate
    would make the frames wait longer and longer, up to a period; skipping one when the slack is spent
    (about one in 26) keeps the rate and no frame waits."""
    daemon, flight, clock, link, records, frames = build_with_camera(renderer, lambda f, c: SimCamera(f, c, fps=30.3))
    asyncio.run(fly(daemon, clock, 10.0))
    assert 290 <= len(records) <= 300  # at most rate_hz
    assert all(r.time == f.received for r, f in zip(records, frames))
    steps = np.diff([f.seq for f in frames])
    assert steps.min() == 1 and steps.max() == 2  # no frame twice; a few skipped


class StallingCamera:
    """A frame-triggered camera whose stream can stall: no new frame, no ring (a frozen RTSP server)."""

    def __init__(self, camera):
        self.camera = camera
        self.stalled = False
        self.frame = None

    def subscribe(self, callback):
        self.camera.subscribe(lambda: self.stalled or callback())

    def run(self):
        return self.camera.run()

    def latest(self):
        if not self.stalled:
            self.frame = self.camera.latest()
        return self.frame

    def health(self, now):
        return self.camera.health(now)

    def close(self):
        self.camera.close()


def test_when_frames_stop_the_watchdog_ticks_and_holds_then_frames_run_it_again(renderer):
    daemon, flight, clock, link, records, frames = build_with_camera(renderer, lambda f, c: StallingCamera(SimCamera(f, c)))
    camera = daemon.camera
    script = [(0.2, lambda: daemon.request("engage")), (2.0, lambda: setattr(camera, "stalled", True)),
              (3.0, lambda: setattr(camera, "stalled", False))]
    asyncio.run(fly(daemon, clock, 5.0, script))
    t0 = records[0].time
    during = [r for r in records if 2.05 < r.time - t0 < 3.0]
    np.testing.assert_allclose(np.diff([r.time for r in during]), FRAME_WATCHDOG_PERIODS / 30, atol=1e-9)
    stale = [r for r in during if r.time - t0 > 2.3]
    assert stale and all(r.state == "hold" and "frame_stale" in r.faults and r.command == [0.0] * 4 for r in stale)
    after = [r for r in records if r.time - t0 > 3.05]
    assert np.diff([r.time for r in after]) == pytest.approx(1 / 30)  # on each frame again
    assert records[-1].state == "engaged"


class LoopNeedingPolicy(TruePosePolicy):
    """Its step ends only once the event loop has run a callback: a loop blocked while the tick waits
    for the inference thread holds each step to the deadline."""

    loop = None

    def infer(self, images, odom):
        ran = threading.Event()
        self.loop.call_soon_threadsafe(ran.set)
        ran.wait(2.0)
        return super().infer(images, odom)


def test_the_loop_runs_while_the_inference_thread_computes(renderer):
    config = parse_config({"daemon": {"inference_deadline_ms": 200}, "policies": {"load": ["truth"], "active": "truth"}})
    daemon, flight, clock, link, records = build(renderer, config=config)
    policy = daemon.policies["truth"] = LoopNeedingPolicy(flight, "truth")
    script = [(0.1, lambda: setattr(policy, "loop", asyncio.get_running_loop())), (0.2, lambda: daemon.request("engage"))]
    asyncio.run(fly(daemon, clock, 1.5, script))
    engaged = [r for r in records if r.state == "engaged"]
    assert engaged and all(r.output == "policy" for r in engaged)
    assert daemon.stats.late_inferences == 0 and not any("output_late" in r.faults for r in records)


class SwitchingPolicy(TruePosePolicy):
    """In its first step the operator switches away and back (the loop is free meanwhile), which tells
    it to forget; what it remembered must not be dropped under the step that is using it."""

    daemon = None

    def __init__(self, flight, name):
        super().__init__(flight, name)
        self.events = []

    def infer(self, images, odom):
        self.events.append("step")
        if self.events.count("step") == 1:
            done = threading.Event()

            def switch():
                self.daemon.use("other")
                self.daemon.use(self.name)
                done.set()

            self.daemon.loop.call_soon_threadsafe(switch)
            done.wait(2.0)
        outputs = super().infer(images, odom)
        self.events.append("stepped")
        return outputs

    def reset(self):
        self.events.append("reset")


def test_a_policy_told_to_forget_during_its_step_forgets_after_it(renderer):
    daemon, flight, clock, link, records = build(renderer)
    policy = daemon.policies["truth"] = SwitchingPolicy(flight, "truth")
    daemon.policies["other"] = TruePosePolicy(flight, "other")
    policy.daemon = daemon
    script = [(0.1, lambda: setattr(daemon, "loop", asyncio.get_running_loop())), (0.2, lambda: daemon.request("engage"))]
    asyncio.run(fly(daemon, clock, 1.0, script))
    first = policy.events.index("step")
    assert policy.events[first:first + 3] == ["step", "stepped", "reset"]
