"""A camera for any MAVLink vehicle, flown: the daemon (`follower run`, A2) flies the simulated PX4 on video
from `follower sim camera`, which knows the vehicle only through its MAVLink (ATTITUDE, LOCAL_POSITION_NED
from the vehicle's second endpoint, --mirror), as it would fly ArduPilot SITL or PX4 SIH; then the same
flight on the vehicle's own camera. Both hold the scripted, moving user, and their median distance errors,
taken over the same stretch of vehicle time (the user is where it is at a vehicle time), agree.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.hil.test_vehicles import fly_engaged, take_off_and_engage

pytestmark = pytest.mark.slow

FLY_S = 15.0
AGREE_M = 0.05  # the two cameras' median distance errors


class Scored:
    """fly_engaged's vehicle: the truth of the vehicle and, where there is one, of the pose camera."""

    def __init__(self, vehicle):
        self.vehicle = vehicle

    def state(self) -> dict:
        truth = {"vehicle": self.vehicle.state()}
        if self.vehicle.camera_truth is not None:
            truth["camera"] = self.vehicle.camera_truth.truth()
        return truth


def fly(hil, pose_camera: bool) -> list[dict]:
    vehicle = hil.vehicle("px4", pose_camera=pose_camera)
    daemon = hil.daemon(vehicle, policy="a2")
    take_off_and_engage(vehicle, daemon)
    truths = fly_engaged(Scored(vehicle), daemon, FLY_S)
    for process in (daemon.process, vehicle.process, vehicle.camera):  # one flight at a time on this machine
        if process is not None:
            process.stop()
    return truths


def errors(truths: list[dict], source: str) -> np.ndarray:
    """(vehicle time, distance error, azimuth error) of each sample, from `source`'s truth."""
    return np.array([(t[source]["t"], t[source]["errors"]["distance"], t[source]["errors"]["azimuth"]) for t in truths])


def test_a2_holds_the_moving_user_on_video_from_the_vehicles_mavlink_pose_as_on_its_own_camera(hil):
    posed = fly(hil, pose_camera=True)
    own = fly(hil, pose_camera=False)

    camera, vehicle, reference = errors(posed, "camera"), errors(posed, "vehicle"), errors(own, "vehicle")
    # The camera's truth scores the flight as the vehicle's own does (sampled together: a few ms apart).
    assert np.median(np.abs(camera[:, 1] - vehicle[:, 1])) < 0.02
    last = posed[-1]["camera"]
    assert last["malformed"] == last["rejected"] == 0 and last["vehicle"] == [1, 1]
    # The same stretch of vehicle time in both flights: the same user's moves.
    start, end = max(camera[0, 0], reference[0, 0]), min(camera[-1, 0], reference[-1, 0])
    assert end - start > 10.0, f"the flights overlap for {end - start:.1f} s of vehicle time only"
    window = lambda e: e[(e[:, 0] >= start) & (e[:, 0] <= end)]  # noqa: E731
    camera, reference = window(camera), window(reference)
    ours, theirs = np.median(camera[:, 1]), np.median(reference[:, 1])
    print(f"\nPOSE CAMERA px4 A2, vehicle time {start:.1f}-{end:.1f} s: median distance error {ours:.3f} m "
          f"(stale frames {last['stale_frames']}, streams {last['rates']}); on the vehicle's own camera "
          f"{theirs:.3f} m; azimuth p90 {math.degrees(np.percentile(camera[:, 2], 90)):.1f} vs "
          f"{math.degrees(np.percentile(reference[:, 2], 90)):.1f} deg")
    assert ours < 0.6 and np.percentile(camera[:, 2], 90) < math.radians(35)
    assert abs(ours - theirs) < AGREE_M, f"median distance error {ours:.3f} m here, {theirs:.3f} m on the vehicle's camera"
