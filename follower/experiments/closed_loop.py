"""Closed-loop flights: each policy flies the simulated world through the daemon, from the same start,
following the same scripted user, with the same seeds. Reports how well each holds its station and
draws the trajectories seen from above.

The reference "C(true pose)" is controller C fed the simulator's true head pose (follower.sim.oracle):
what A1 would do with a perfect M1, so the gap to it is what perception costs.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from follower.config import parse_config
from follower.core.jsonable import to_json
from follower.daemon.clock import VirtualClock
from follower.daemon.runtime import Daemon
from follower.sim.devices import simulated_world
from follower.sim.oracle import TruePosePolicy

REFERENCE = "C(true pose)"
ENGAGE_AT = 0.5  # s of flight before the operator engages: a flight must be longer to measure anything


@dataclass
class Track:
    t: list[float] = field(default_factory=list)
    drone: list[list[float]] = field(default_factory=list)  # x, y, z, yaw (world)
    head: list[list[float]] = field(default_factory=list)  # x, y, z, head yaw (world)
    errors: list[tuple[float, float, float]] = field(default_factory=list)  # engaged ticks only


def fly(policy_dir: str | Path | None, seed: int, seconds: float, renderer=None) -> Track:
    """One flight on the virtual clock; policy_dir None flies the reference."""
    from follower.policy.registry import load_policy

    if not seconds > ENGAGE_AT:  # the engage request would wait for a clock that has stopped
        raise ValueError(f"a closed-loop flight must last more than {ENGAGE_AT:g} s (the engage delay), got {seconds:g}")

    clock = VirtualClock(0.0)
    flight, camera, link = simulated_world(seed, clock, renderer)
    policy = TruePosePolicy(flight) if policy_dir is None else load_policy(policy_dir)
    policy.warm_up()
    config = parse_config({"daemon": {"inference_deadline_ms": 1000},  # virtual time: compute is free
                           "policies": {"load": ["p"], "active": "p"}})
    track = Track()

    def on_tick(record):
        s = flight.drone.state
        person = flight.user.state(s.t)
        track.t.append(record.time)
        track.drone.append([*map(float, s.position), float(s.yaw)])
        track.head.append([*map(float, flight.head_world()), float(person.head_yaw)])
        if record.state == "engaged":
            track.errors.append(flight.errors())

    daemon = Daemon(config, camera, link, {"p": policy}, clock, on_tick=on_tick)

    async def main():
        async def engage():
            await clock.wait_until(ENGAGE_AT)
            daemon.request("engage")

        task = asyncio.ensure_future(engage())
        try:
            await daemon.run(duration=seconds)
        finally:
            if not task.done():
                task.cancel()  # the flight ended first: it would wait for a clock that has stopped
        if not task.cancelled():
            task.result()  # the engage request's own error, if any

    asyncio.run(main())
    return track


def error_summary(rows, period: float) -> dict:
    """Medians (and p90) of per-tick (distance, angle, facing) errors; `seconds` of engaged flight."""
    e = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
    if not len(e):
        return {"seconds": 0.0}
    return {
        "seconds": len(e) * period,
        "distance_error_median": float(np.median(e[:, 0])),
        "distance_error_p90": float(np.percentile(e[:, 0], 90)),
        "angle_error_median": float(np.median(e[:, 1])),
        "angle_error_p90": float(np.percentile(e[:, 1], 90)),
        "facing_error_median": float(np.median(e[:, 2])),
    }


def summarise(tracks: list[Track], period: float) -> dict:
    return error_summary([row for tr in tracks for row in tr.errors], period)


def run(policy_dirs: list[str | Path], seeds: list[int], seconds: float, out: Path, progress: bool = True) -> dict:
    from tqdm import tqdm

    from follower.sim.render import Renderer

    out.mkdir(parents=True, exist_ok=True)
    renderer = Renderer()
    named = [(REFERENCE, None)] + [(Path(p).name, p) for p in policy_dirs]
    results, first_tracks = {}, {}
    with tqdm(total=len(named) * len(seeds), desc="closed loop", unit="flight", disable=not progress) as bar:
        for name, folder in named:
            tracks = []
            for seed in seeds:
                tracks.append(fly(folder, seed, seconds, renderer))
                bar.update()
            results[name] = summarise(tracks, 1.0 / 30.0)
            # Each seed draws another person: the spread over people, and who is hardest to follow.
            per_seed = {str(seed): error_summary(tr.errors, 1.0 / 30.0) for seed, tr in zip(seeds, tracks)}
            results[name]["per_seed"] = per_seed
            flown = {k: v for k, v in per_seed.items() if v.get("seconds")}
            if flown:
                worst = max(flown, key=lambda k: flown[k]["distance_error_median"])
                results[name]["worst_seed"] = int(worst)
                results[name]["worst_distance_error_median"] = flown[worst]["distance_error_median"]
            first_tracks[name] = tracks[0]
    renderer.close()
    results = {"seconds_per_flight": seconds, "seeds": seeds, "approaches": results}
    (out / "closed_loop.json").write_text(to_json(results, indent=2) + "\n")
    (out / "closed_loop.md").write_text(table(results))
    plot_tracks(first_tracks, out / "trajectories.png")
    return results


def table(results: dict) -> str:
    lines = [f"Closed loop: {len(results['seeds'])} flights of {results['seconds_per_flight']:g} s per approach "
             "(scripted user), engaged ticks only. Errors in m and rad.", "",
             "| approach | seconds | distance error median | p90 | angle error median | p90 | facing error median "
             "| worst person (seed): distance error median |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, a in results["approaches"].items():
        if not a.get("seconds"):
            lines.append(f"| {name} | 0 | | | | | | |")
            continue
        worst = f"{a['worst_distance_error_median']:.3f} ({a['worst_seed']})" if "worst_seed" in a else ""
        lines.append(f"| {name} | {a['seconds']:.0f} | {a['distance_error_median']:.3f} | {a['distance_error_p90']:.3f} | "
                     f"{a['angle_error_median']:.3f} | {a['angle_error_p90']:.3f} | {a['facing_error_median']:.3f} | {worst} |")
    return "\n".join(lines) + "\n"


def plot_tracks(tracks: dict[str, Track], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(tracks), figsize=(3.2 * len(tracks), 3.4), dpi=110, sharex=True, sharey=True)
    for ax, (name, tr) in zip(np.atleast_1d(axes), tracks.items()):
        d, h = np.array(tr.drone), np.array(tr.head)
        ax.plot(h[:, 0], h[:, 1], color="tab:orange", lw=1.2, label="head")
        ax.plot(d[:, 0], d[:, 1], color="tab:blue", lw=1.0, label="drone")
        step = max(1, len(d) // 25)
        ax.quiver(d[::step, 0], d[::step, 1], np.cos(d[::step, 3]), np.sin(d[::step, 3]), color="tab:blue",
                  scale=18, width=0.006, alpha=0.6)
        ax.quiver(h[::step, 0], h[::step, 1], np.cos(h[::step, 3]), np.sin(h[::step, 3]), color="tab:orange",
                  scale=18, width=0.006, alpha=0.6)
        ax.set_title(name, fontsize=9)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_xlabel("x (m)")
    np.atleast_1d(axes)[0].set_ylabel("y (m)")
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="lower left")
    fig.suptitle("Seen from above: the drone's path and heading, and the user's head", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
