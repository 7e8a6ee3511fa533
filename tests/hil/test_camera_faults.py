"""Faults on the camera path, injected in the simulated vehicle's camera (follower/sim/vehicles/camera.py)
while the daemon flies it with A1, and what the vehicle then receives.

One ArduPilot vehicle (RTSP) and one daemon serve all the faults (the Bebop's RTP camera gets its own
in test_camera_faults_bebop.py; starting and taking off is most of the time). Each fault starts from ENGAGED with the
policy's commands streaming. For each fault, from the vehicle's side: within the stale-frame limit
(150 ms, measured from the render time each frame carries) plus a margin it receives only hover
setpoints (ArduPilot: a level attitude target with thrust 0.5; Bebop: PCMD with flag 0),
until the video has been back for the hold-off (500 ms); the daemon's status meanwhile says HOLD with
the fault. What the vehicle received comes from its own log of every command (the side channel's
"commands"), so a loaded machine cannot make the test miss one. The measured figures are printed
(pytest -s) and kept in FIGURES.
"""

from __future__ import annotations

import threading
import time

import pytest

from follower.daemon.console import ConsoleClient
from tests.hil.conftest import is_hover, start_daemon, start_vehicle, wait_for
from tests.hil.test_vehicles import take_off_and_engage

pytestmark = pytest.mark.slow

FRAME_MAX_AGE = 0.150  # s: supervisor.frame_max_age_ms (the daemon's default, which start_daemon keeps)
HOLDOFF = 0.500  # s: supervisor.holdoff_ms
# Past the frame limit: the picture's way to the daemon (encode, RTSP, decode: about a frame period),
# one tick (33 ms), the link, and this test's bracket of the injection time (up to 60 ms, counted
# against the daemon), on a 2-core machine shared with other tests (one flat-grey run took 387 ms).
HOVER_MARGIN = 0.250
RESUME_SLACK = 0.060  # s: the status poll's granularity, in both directions
RESUME_LATE = 0.400  # s: how much later than the hold-off the vehicle may see the policy again
# s: a command's way from the daemon's tick to the vehicle's log (loopback, then the vehicle's event
# loop, which a loaded machine can delay): a status answered this long before the vehicle logged the
# policy's first command again may already say ENGAGED
RECEIVE_SLACK = 0.050
MAX_GAP = 0.250  # s: the longest the vehicle may go without a setpoint during the hold (the dead-man is 0.5 s)

FIGURES: dict[str, dict] = {}

# The movement command each vehicle logs; the daemon's hover and the policy's commands both are one.
MOVEMENT = {"ardupilot": "SET_ATTITUDE_TARGET", "bebop": "ardrone3.Piloting.PCMD"}


def setpoints(vehicle, since: float) -> list[tuple[float, bool]]:
    """(our clock at receipt, hover?) of every movement command the vehicle received after `since`,
    from the vehicle's own log: nothing is missed, however loaded the machine."""
    name = MOVEMENT[vehicle.protocol]
    return [(t, is_hover(n, f)) for t, n, f in vehicle.truth.commands(since=since) if n == name]


class Recorder:
    """The daemon's status, sampled in a thread of its own until stop() (the vehicle keeps its own log
    of what it received: see setpoints())."""

    def __init__(self, daemon):
        self.console = ConsoleClient(daemon.console.endpoint, timeout=2.0)
        # (our clock at the reply, state, faults, our clock at the request): the state held at some
        # moment between the two, and a loaded machine can make that span long
        self.status: list[tuple[float, str, tuple[str, ...], float]] = []
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._daemon_loop, daemon=True)
        self._thread.start()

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
        self._thread.join(5.0)
        self.console.close()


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


def engaged_and_moving(vehicle, daemon, seconds: float = 1.0) -> None:
    """ENGAGED (engaging again if needed), then the policy's commands reach the vehicle for `seconds`:
    the check below can tell them from a hover."""
    if daemon.status()["state"] != "engaged":
        wait_for(lambda: daemon.request("engage")["ok"], 10, "engage to be accepted")
        wait_for(lambda: daemon.status()["state"] == "engaged", 5, "the daemon to engage")
    start = time.monotonic()
    time.sleep(seconds)
    received = setpoints(vehicle, start)
    moving = sum(1 for _, hover in received if not hover)
    assert moving >= 10, (f"only {moving} policy setpoints (of {len(received)}) in {seconds:g} s before the fault; "
                          f"the daemon: {daemon.status()['reason']}")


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
    recorder = Recorder(daemon)
    try:
        engaged_and_moving(vehicle, daemon)
        t_pre = time.monotonic()  # the fault starts after this
        reply = vehicle.truth.fault("camera", fault, **args)
        t_post = time.monotonic()  # ... and before this
        assert reply["ok"], reply

        # HOLD must come within the frame limit: fail fast (with what the vehicle got) if it does not.
        def held():
            return any(state == "hold" for t, state, _, _ in list(recorder.status) if t > t_pre)
        deadline = t_pre + FRAME_MAX_AGE + HOVER_MARGIN + 0.5
        while time.monotonic() < deadline and not held():
            time.sleep(0.02)
        if not held():
            time.sleep(max(0.0, t_pre + args["seconds"] - time.monotonic()))  # let the fault end first
            moving = sum(1 for t, hover in setpoints(vehicle, t_pre + 0.3) if t < t_pre + args["seconds"] and not hover)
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

    received = setpoints(vehicle, t_pre)
    first_hover = next((i for i, (_, hover) in enumerate(received) if hover), None)
    assert first_hover is not None, f"{fault}: the vehicle never received a hover"
    t_hover = received[first_hover][0]
    resume = next((i for i in range(first_hover, len(received)) if not received[i][1]), None)
    assert resume is not None, f"{fault}: the vehicle never received the policy's commands again"
    t_resume = received[resume][0]
    hold = [t for t, _ in received[first_hover:resume + 1]]  # hovers, then the policy's first command

    # Status during the hold: HOLD with the fault, and when the video came back (no faults any more).
    # Only statuses asked after the vehicle received the first hover and answered before the policy's
    # first command again could have reached it.
    during = [(t, state, faults) for t, state, faults, asked in recorder.status
              if t_hover <= asked and t < t_resume - RECEIVE_SLACK]
    assert during, f"{fault}: no daemon status sampled during the hold"
    assert all(state == "hold" for _, state, _ in during), \
        f"{fault}: the daemon said {sorted({s for _, s, _ in during})} while the vehicle hovered: " + ", ".join(
            f"{state} {1000 * (t - t_hover):.0f} ms into it" for t, state, _ in during if state != "hold")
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
        "max_gap_ms": round(1000 * max(b - a for a, b in zip(hold, hold[1:]))),  # the hover kept streaming
    }
    FIGURES[f"{vehicle.protocol} " + (fault if fault != "corrupt" else f"corrupt-{args['kind']}")] = figures
    print(f"\n{fault} {args}: {figures}")

    assert t_hover - t_pre <= FRAME_MAX_AGE + HOVER_MARGIN, f"{fault}: hover only after {figures['to_hover_ms']} ms"
    # Video cannot be back before the fault ended, and the policy flies only a hold-off after that.
    assert t_resume >= t_pre + seconds + HOLDOFF, \
        f"{fault}: the policy flew {figures['resume_after_end_ms']} ms after the end"
    assert HOLDOFF - RESUME_SLACK <= t_resume - clear <= HOLDOFF + RESUME_LATE, \
        f"{fault}: resumed {figures['resume_after_video_ms']} ms after the video came back"
    assert figures["max_gap_ms"] <= 1000 * MAX_GAP, f"{fault}: the vehicle went {figures['max_gap_ms']} ms without a setpoint"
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
