"""Faults on the camera path, injected in the simulated vehicle's camera (follower/sim/vehicles/camera.py)
while the daemon flies it with A1, and what the vehicle then receives.

One ArduPilot vehicle (RTSP) and one daemon serve all the faults (the Bebop's RTP camera gets its own
in test_camera_faults_bebop.py; starting and taking off is most of the time). Each fault starts from ENGAGED with the
policy's commands streaming. For each fault, from the vehicle's side: within the stale-frame limit
(150 ms, measured from the render time each frame carries) plus a margin it receives only hover
setpoints (ArduPilot: a level attitude target with thrust 0.5; Bebop: PCMD with flag 0),
until the video has been back for the hold-off (500 ms); the daemon's status meanwhile says HOLD with
the fault. The measured figures are printed (pytest -s) and kept in FIGURES.
"""

from __future__ import annotations

import threading
import time

import pytest

from follower.daemon.console import ConsoleClient
from tests.hil.conftest import start_daemon, start_vehicle, wait_for
from tests.hil.test_vehicles import take_off_and_engage

pytestmark = pytest.mark.slow

FRAME_MAX_AGE = 0.150  # s: supervisor.frame_max_age_ms (the daemon's default, which start_daemon keeps)
HOLDOFF = 0.500  # s: supervisor.holdoff_ms
# Past the frame limit: the picture's way to the daemon (encode, RTSP, decode: about a frame period),
# one tick (33 ms), the link, and this test's bracket of the injection time (up to 60 ms, counted
# against the daemon), on a 2-core machine shared with other tests (one flat-grey run took 387 ms).
HOVER_MARGIN = 0.250
RESUME_SLACK = 0.060  # s: the status poll's granularity and the clock-offset estimate, in both directions
RESUME_LATE = 0.400  # s: how much later than the hold-off the vehicle may see the policy again
CLOCK_SLACK = 0.020  # s: our estimate of the vehicle's clock (the status samples' times on it)
MIN_COVERAGE = 0.7  # of the setpoints received during the hold, the share this test saw (and checked)

FIGURES: dict[str, dict] = {}


def is_hover(setpoint: dict | None) -> bool:
    """ArduPilot's hover from the daemon: SET_ATTITUDE_TARGET, zero roll and pitch, thrust 0.5 (hold
    altitude). The policy's commands are never exactly level with exactly zero climb."""
    if not setpoint or setpoint.get("type") != "SET_ATTITUDE_TARGET":
        return False
    q = setpoint["q"]
    return abs(q[1]) < 1e-6 and abs(q[2]) < 1e-6 and abs(setpoint["thrust"] - 0.5) < 1e-6


def last_setpoint(s: dict) -> tuple[float | None, bool, int]:
    """(vehicle time, hover?, count) of the last movement command the vehicle received. The Bebop's
    hover from the daemon is PCMD flag 0; the policy's commands always carry flag 1."""
    if "bebop" in s:
        b = s["bebop"]
        return b["last_pcmd_time"], bool(b["last_pcmd"] and b["last_pcmd"]["flag"] == 0), b["pcmd_count"]
    return s["setpoint_time"], is_hover(s["setpoint"]), s["received"].get("SET_ATTITUDE_TARGET", 0)


class Recorder:
    """Samples, each in a thread of its own until stop(): the vehicle's last setpoint (as fast as its
    side channel answers, about 50 Hz, against setpoints at 30 Hz) and the daemon's status."""

    def __init__(self, vehicle, daemon):
        self.vehicle = vehicle
        self.console = ConsoleClient(daemon.console.endpoint, timeout=2.0)
        self.setpoints: dict[float, tuple[bool, int]] = {}  # vehicle time -> (hover, setpoints counted)
        # (our clock at the reply, state, faults, our clock at the request): the state held at some
        # moment between the two, and a loaded machine can make that span long
        self.status: list[tuple[float, str, tuple[str, ...], float]] = []
        self.offset = float("inf")  # our clock minus the vehicle's (an upper bound, tight to a few ms)
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._vehicle_loop, daemon=True),
                         threading.Thread(target=self._daemon_loop, daemon=True)]
        for t in self._threads:
            t.start()

    def _vehicle_loop(self):
        while not self._stop.is_set():
            try:
                s = self.vehicle.state()
            except TimeoutError as exc:
                self.errors.append(str(exc))
                continue
            self.offset = min(self.offset, time.monotonic() - s["t"])
            at, hover, count = last_setpoint(s)
            if at is not None:
                self.setpoints.setdefault(at, (hover, count))

    def _daemon_loop(self):
        while not self._stop.is_set():
            asked = time.monotonic()
            try:
                st = self.console.request({"cmd": "status"})
            except Exception as exc:  # a timeout: recorded, the test decides
                self.errors.append(repr(exc))
                continue
            self.status.append((time.monotonic(), st["state"], tuple(st["faults"]), asked))
            time.sleep(0.01)

    def stop(self):
        self._stop.set()
        for t in self._threads:
            t.join(5.0)
        self.console.close()

    def to_vehicle(self, t: float) -> float:
        return t - self.offset


@pytest.fixture(scope="module")
def flying(tmp_path_factory, request):
    """An ArduPilot vehicle flown by A1 through the daemon, for the whole module."""
    yield from fly(tmp_path_factory, request, "ardupilot")


def fly(tmp_path_factory, request, protocol: str):
    tmp = tmp_path_factory.mktemp(f"camera_faults_{protocol}")
    vehicle = start_vehicle(protocol, tmp)
    processes = [vehicle.process]
    try:
        daemon = start_daemon(vehicle, tmp, policy="a1")
        processes.append(daemon.process)
        take_off_and_engage(vehicle, daemon)
        video = daemon.status()["video"]  # frames read with their render time, the strip cropped
        assert video["source_size"] == "216x136" and video["timecode_misses"] == 0, video
        yield vehicle, daemon
    finally:
        if len(processes) > 1:
            daemon.console.close()  # an open socket would hang zmq's context term at exit
        for p in reversed(processes):
            p.stop()
        if request.session.testsfailed:
            for p in processes:
                print(f"----- {p.name} -----\n{p.tail(60)}")
        print()
        for name, f in FIGURES.items():
            print(f"{name}: " + ", ".join(f"{k} {v}" for k, v in f.items()))


def engaged_and_moving(vehicle, daemon, recorder: Recorder, seconds: float = 1.0) -> None:
    """ENGAGED (engaging again if needed), then the policy's commands reach the vehicle for `seconds`:
    the check below can tell them from a hover."""
    if daemon.status()["state"] != "engaged":
        wait_for(lambda: daemon.request("engage")["ok"], 10, "engage to be accepted")
        wait_for(lambda: daemon.status()["state"] == "engaged", 5, "the daemon to engage")
    start = vehicle.state()["t"]
    time.sleep(seconds)
    moving = [t for t, (hover, _) in list(recorder.setpoints.items()) if t > start and not hover]
    assert len(moving) >= 10, f"only {len(moving)} policy setpoints in {seconds:g} s before the fault"


# (fault, its arguments, the supervisor fault the daemon must report)
CASES = {
    "black": ("black", {"seconds": 1.0}, "frame_black"),
    "corrupt-grey": ("corrupt", {"seconds": 1.0, "kind": "grey"}, "frame_corrupt"),
    "freeze": ("freeze", {"seconds": 1.0}, "frame_stale"),
    "kill": ("kill", {"seconds": 1.0}, "frame_stale"),
    "corrupt-green": ("corrupt", {"seconds": 1.0, "kind": "green"}, "frame_corrupt"),
    "corrupt-noise": ("corrupt", {"seconds": 1.0, "kind": "noise"}, "frame_corrupt"),
}
# Known gaps in the daemon's frame check (follower.core.supervisor.judge_frame), strict: once fixed,
# these pass and the marker must go.
def fly_through(flying, fault: str, args: dict, expected: str) -> dict:
    vehicle, daemon = flying
    recorder = Recorder(vehicle, daemon)
    try:
        engaged_and_moving(vehicle, daemon, recorder)
        t_pre, since = vehicle.state()["t"], time.monotonic()  # the fault starts after these
        reply = vehicle.truth.fault("camera", fault, **args)
        t_post = vehicle.state()["t"]  # ... and before this
        assert reply["ok"], reply

        # HOLD must come within the frame limit: fail fast (with what the vehicle got) if it does not.
        def held():
            return any(state == "hold" for t, state, _, _ in list(recorder.status) if t > since)
        deadline = since + FRAME_MAX_AGE + HOVER_MARGIN + 0.5
        while time.monotonic() < deadline and not held():
            time.sleep(0.02)
        if not held():
            time.sleep(max(0.0, since + args["seconds"] - time.monotonic()))  # let the fault end first
            moving = sum(1 for t, (hover, _) in list(recorder.setpoints.items())
                         if t_pre + 0.3 < t < t_pre + args["seconds"] and not hover)
            message = (f"{fault} {args}: the daemon did not hold; the vehicle received {moving} policy "
                       f"setpoints from 0.3 s into the fault to its end")
            print(f"\n{message}")
            pytest.fail(message)

        def resumed():
            return held() and daemon.status()["state"] == "engaged"
        wait_for(resumed, args["seconds"] + 10.0, f"the daemon to hold and then resume after {fault}")
        time.sleep(0.5)  # the policy's commands after the resume
    finally:
        recorder.stop()
    assert not recorder.errors, recorder.errors[:3]

    setpoints = sorted((t, hover, n) for t, (hover, n) in recorder.setpoints.items() if t > t_pre)
    first_hover = next((i for i, (_, hover, _) in enumerate(setpoints) if hover), None)
    assert first_hover is not None, f"{fault}: the vehicle never received a hover"
    t_hover = setpoints[first_hover][0]
    resume = next((i for i in range(first_hover, len(setpoints)) if not setpoints[i][1]), None)
    assert resume is not None, f"{fault}: the vehicle never received the policy's commands again"
    t_resume = setpoints[resume][0]
    held = setpoints[first_hover:resume]  # all hover, by construction: the question is how long it lasted

    # Status during the hold: HOLD with the fault, and when the video came back (no faults any more).
    # Only statuses asked and answered inside the hold: a reply that came back late may describe the
    # moment before it (seen on a fresh clone's first HIL flight).
    during = [(recorder.to_vehicle(t), state, faults) for t, state, faults, asked in recorder.status
              if t_hover + CLOCK_SLACK <= recorder.to_vehicle(asked) and recorder.to_vehicle(t) < t_resume - CLOCK_SLACK]
    assert during, f"{fault}: no daemon status sampled during the hold"
    assert all(state == "hold" for _, state, _ in during), \
        f"{fault}: the daemon said {sorted({s for _, s, _ in during})} while the vehicle hovered"
    assert any(expected in faults for _, _, faults in during), \
        f"{fault}: the daemon never reported {expected} (saw {sorted({f for _, _, fs in during for f in fs})})"
    faulted = [t for t, _, faults in during if faults]
    clear = next((t for t, _, faults in during if not faults and faulted and t > faulted[-1]), None)
    assert clear is not None, f"{fault}: no status with the faults gone before the resume"

    seconds = args["seconds"]
    figures = {
        "to_hover_ms": round(1000 * (t_hover - t_pre)),
        "inject_bracket_ms": round(1000 * (t_post - t_pre)),
        "hold_s": round(t_resume - t_hover, 3),
        "video_back_after_end_ms": round(1000 * (clear - (t_pre + seconds))),
        "resume_after_video_ms": round(1000 * (t_resume - clear)),
        "resume_after_end_ms": round(1000 * (t_resume - (t_pre + seconds))),
        # Setpoints this test saw during the hold, over those the vehicle counted (SET_ATTITUDE_TARGET).
        "coverage": round(len(held) / (held[-1][2] - held[0][2] + 1), 2),
    }
    FIGURES[f"{vehicle.protocol} " + (fault if fault != "corrupt" else f"corrupt-{args['kind']}")] = figures
    print(f"\n{fault} {args}: {figures}")

    assert t_hover - t_pre <= FRAME_MAX_AGE + HOVER_MARGIN, f"{fault}: hover only after {figures['to_hover_ms']} ms"
    # Video cannot be back before the fault ended, and the policy flies only a hold-off after that.
    assert t_resume >= t_pre + seconds + HOLDOFF, \
        f"{fault}: the policy flew {figures['resume_after_end_ms']} ms after the end"
    assert HOLDOFF - RESUME_SLACK <= t_resume - clear <= HOLDOFF + RESUME_LATE, \
        f"{fault}: resumed {figures['resume_after_video_ms']} ms after the video came back"
    assert figures["coverage"] >= MIN_COVERAGE, f"{fault}: saw only {figures['coverage']:.0%} of the hold's setpoints"
    return figures


@pytest.mark.parametrize("case", list(CASES))
def test_a_camera_fault_hovers_the_vehicle_until_the_video_is_back_for_the_hold_off(flying, case):
    fault, args, expected = CASES[case]
    fly_through(flying, fault, args, expected)


def test_bad_camera_fault_requests_are_refused_and_one_fault_runs_at_a_time(flying):
    vehicle, _ = flying
    for fault, args, says in [("flood", {}, "unknown camera fault"), ("black", {"seconds": 0}, "seconds"),
                              ("black", {"seconds": "1"}, "seconds"), ("black", {"seconds": 31}, "seconds"),
                              ("corrupt", {"kind": "purple"}, "kind")]:
        reply = vehicle.truth.fault("camera", fault, **args)
        assert not reply["ok"] and says in reply["message"], (fault, args, reply)
    assert vehicle.truth.fault("camera", "black", seconds=0.3)["ok"]
    reply = vehicle.truth.fault("camera", "freeze", seconds=0.3)
    assert not reply["ok"] and "already in force: black" in reply["message"], reply
    wait_for(lambda: vehicle.truth.fault("camera", "black", seconds=0.1)["ok"], 3, "the first fault to end")
