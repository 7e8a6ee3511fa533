"""Hardware-in-the-loop flight figures: the daemon (`follower run`) flies each simulated vehicle over its
real protocol, with the camera over RTSP, and is then killed with SIGKILL.

    .venv/bin/python -m bench.hil_flight [--protocols ardupilot px4 bebop] [--seconds 20] [--policy a1]

Prints, per vehicle: the time from the operator's take-off to the hover, the median and p90 distance
error and the p90 azimuth of the user (from the vehicle's truth), the daemon's tick figures, and the time
from the kill to a hover the vehicle holds on its own.
"""

from __future__ import annotations

import argparse
import math
import signal
import tempfile
import time
from pathlib import Path

import numpy as np

from tests.hil.conftest import start_daemon, start_vehicle, wait_for
from tests.hil.test_vehicles import take_off_and_engage


def hovering(state: dict) -> bool:
    return max(abs(v) for v in state["tilt"]) < math.radians(1.5) and abs(state["velocity"][2]) < 0.1 \
        and abs(state["wz"]) < 0.05


def fly(protocol: str, seconds: float, policy: str, tmp: Path) -> None:
    vehicle = start_vehicle(protocol, tmp)
    daemon = start_daemon(vehicle, tmp, policy)
    try:
        t0 = time.monotonic()
        take_off_and_engage(vehicle, daemon)
        engaged_after = time.monotonic() - t0
        errors, start = [], daemon.status()
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            truth = vehicle.state()
            errors.append((truth["errors"]["distance"], truth["errors"]["azimuth"]))
            time.sleep(0.1)
        end = daemon.status()
        e = np.array(errors)
        killed = vehicle.state()["t"]
        daemon.process.signal(signal.SIGKILL)
        hover = wait_for(lambda: hovering(s := vehicle.state()) and s, 10, "a hover")
        print(f"{protocol:>9}: engaged {engaged_after:4.1f} s after take-off | distance error median "
              f"{np.median(e[:, 0]):.2f} m p90 {np.percentile(e[:, 0], 90):.2f} m | azimuth p90 "
              f"{math.degrees(np.percentile(e[:, 1], 90)):4.1f} deg | {end['ticks'] - start['ticks']} ticks, "
              f"{end['deadline_misses'] - start['deadline_misses']} deadline misses, "
              f"{end['late_inferences'] - start['late_inferences']} late inferences | "
              f"hover {hover['t'] - killed:.2f} s after kill -9")
    finally:
        daemon.process.stop()
        vehicle.process.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--protocols", nargs="+", default=["ardupilot", "px4", "bebop"])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--policy", default="a1")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for protocol in args.protocols:
            fly(protocol, args.seconds, args.policy, Path(tmp))


if __name__ == "__main__":
    main()
