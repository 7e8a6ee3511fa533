"""HIL flight per vehicle: take-off to engaged, station keeping, and the hover after a kill -9 of the daemon.

    python -m bench hil_flight [--protocols ardupilot px4 bebop] [--seconds 20] [--policy a1] [--json PATH]

The daemon (`follower run`) flies each simulated vehicle over its real protocol, with the camera over
RTSP (RTP/SDP for the Bebop), and is then killed with SIGKILL.

Prints, per vehicle: the time from the operator's take-off to the hover, the median and p90 distance
error and the p90 azimuth of the user (from the vehicle's truth), the daemon's tick figures, and the time
from the kill to a hover the vehicle holds on its own.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import need_gstreamer, policy_name, positive, standalone
from tests.hil.conftest import PROTOCOLS, start_daemon, start_vehicle, wait_for
from tests.hil.test_vehicles import take_off_and_engage


def hovering(state: dict) -> bool:
    return max(abs(v) for v in state["tilt"]) < math.radians(1.5) and abs(state["velocity"][2]) < 0.1 \
        and abs(state["wz"]) < 0.05


def fly(protocol: str, seconds: float, policy: str, tmp: Path) -> dict:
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
        figures = {"engaged_after_take_off_s": engaged_after, "distance_error_median_m": float(np.median(e[:, 0])),
                   "distance_error_p90_m": float(np.percentile(e[:, 0], 90)),
                   "azimuth_error_p90_deg": math.degrees(np.percentile(e[:, 1], 90)),
                   "ticks_count": end["ticks"] - start["ticks"],
                   "deadline_misses_count": end["deadline_misses"] - start["deadline_misses"],
                   "late_inferences_count": end["late_inferences"] - start["late_inferences"],
                   "hover_after_kill_s": hover["t"] - killed}
        print(f"{protocol:>9}: engaged {engaged_after:4.1f} s after take-off | distance error median "
              f"{figures['distance_error_median_m']:.2f} m p90 {figures['distance_error_p90_m']:.2f} m | azimuth p90 "
              f"{figures['azimuth_error_p90_deg']:4.1f} deg | {figures['ticks_count']} ticks, "
              f"{figures['deadline_misses_count']} deadline misses, {figures['late_inferences_count']} late inferences | "
              f"hover {figures['hover_after_kill_s']:.2f} s after kill -9")
        return figures
    finally:
        daemon.process.stop()
        vehicle.process.stop()


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--protocols", nargs="+", choices=PROTOCOLS, default=list(PROTOCOLS))
    parser.add_argument("--seconds", type=positive(float, high=3600.0), default=20.0, help="of engaged flight each")
    parser.add_argument("--policy", type=policy_name, default="a1", help="a name under policies/")
    args = parser.parse_args(argv)
    need_gstreamer()
    with tempfile.TemporaryDirectory() as tmp:
        return {protocol: fly(protocol, args.seconds, args.policy, Path(tmp)) for protocol in args.protocols}


if __name__ == "__main__":
    sys.exit(standalone(__file__))
