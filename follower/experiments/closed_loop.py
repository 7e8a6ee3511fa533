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

from follower.compose import Devices, build, open_devices
from follower.config import parse_config
from follower.core.jsonable import to_json
from follower.core.motion import CONTROL_PERIOD
from follower.daemon.clock import VirtualClock
from follower.sim.oracle import TruePosePolicy

REFERENCE = "C(true pose)"
ENGAGE_AT = 0.5  # s of flight before the operator engages: a flight must be longer to measure anything


@dataclass
class Track:
    t: list[float] = field(default_factory=list)
    drone: list[list[float]] = field(default_factory=list)  # x, y, z, yaw (world)
    head: list[list[float]] = field(default_factory=list)  # x, y, z, head yaw (world)
    errors: list[tuple[float, float, float]] = field(default_factory=list)  # engaged ticks only


def fly(policy_dir: str | Path | None, seed: int, seconds: float, renderer=None, *, user=None, start=None,
        look_seed: int | None = None, standoff: float | None = None) -> Track:
    """One flight on the virtual clock; policy_dir None flies the reference. Default: the scripted
    user, drawn by `seed`, the drone starting `standoff` in front of them (default 1.5 m); given `user`
    (e.g. StillUser), that user with the look drawn by `look_seed` and the drone starting at `start`
    (x, y, z, yaw), `seed` drawing only the drone's noise."""
    from follower.policy.registry import load_policy

    if not seconds > ENGAGE_AT:  # the engage request would wait for a clock that has stopped
        raise ValueError(f"a closed-loop flight must last more than {ENGAGE_AT:g} s (the engage delay), got {seconds:g}")

    clock = VirtualClock(0.0)
    config = parse_config({"daemon": {"inference_deadline_ms": 1000},  # virtual time: compute is free
                           "policies": {"load": ["p"], "active": "p"}})
    if user is None:
        devices = open_devices(config, clock, seed, renderer, standoff=standoff)  # the simulated world of `seed`
    else:
        devices = _world_with(user, start, seed, look_seed, clock, renderer)
    flight = devices.world
    policy = TruePosePolicy(flight) if policy_dir is None else load_policy(policy_dir)
    policy.warm_up()
    track = Track()

    def on_tick(record):
        s = flight.drone.state
        person = flight.user.state(s.t)
        track.t.append(record.time)
        track.drone.append([*map(float, s.position), float(s.yaw)])
        track.head.append([*map(float, flight.head_world()), float(person.head_yaw)])
        if record.state == "engaged":
            track.errors.append(flight.errors())

    daemon = build(config, clock, devices, policies={"p": policy}, on_tick=on_tick).daemon
    asyncio.run(daemon.fly(seconds, [(ENGAGE_AT, "engage")]))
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


def start_standoff(seed: int, standoff: tuple[float, float] | None) -> float | None:
    """The distance a flight of `seed` starts at, drawn from the range (the same for every approach)."""
    if standoff is None:
        return None
    return round(float(np.random.default_rng([int(seed), 1_500]).uniform(*standoff)), 3)


def run(policy_dirs: list[str | Path], seeds: list[int], seconds: float, out: Path, progress: bool = True,
        standoff: tuple[float, float] | None = None) -> dict:
    """Every policy (and the reference) flown with every seed; `standoff` (MIN, MAX) starts each seed's
    flight at a distance drawn from it, so the approaches must close or open the distance first."""
    from tqdm import tqdm

    from follower.progress import Heartbeat
    from follower.sim.render import Renderer

    if standoff is not None and not standoff[0] < standoff[1]:
        raise ValueError(f"--standoff MIN MAX needs MIN < MAX, got {standoff[0]:g} {standoff[1]:g}")
    out.mkdir(parents=True, exist_ok=True)
    renderer = Renderer()
    named = [(REFERENCE, None)] + [(Path(p).name, p) for p in policy_dirs]
    results, first_tracks, done = {}, {}, 0
    heartbeat = Heartbeat("closed loop", every=10.0)  # where there is no bar (a log, a pipe)
    with tqdm(total=len(named) * len(seeds), desc="closed loop", unit="flight", disable=not progress) as bar:
        for name, folder in named:
            tracks = []
            for seed in seeds:
                tracks.append(fly(folder, seed, seconds, renderer, standoff=start_standoff(seed, standoff)))
                bar.update()
                done += 1  # a disabled bar counts nothing
                if not progress:
                    heartbeat.beat(f"{done} of {len(named) * len(seeds)} flights ({name}, seed {seed})")
            results[name] = summarise(tracks, CONTROL_PERIOD)
            # Each seed draws another person: the spread over people, and who is hardest to follow.
            per_seed = {str(seed): error_summary(tr.errors, CONTROL_PERIOD) for seed, tr in zip(seeds, tracks)}
            if standoff is not None:
                for seed in seeds:
                    per_seed[str(seed)]["start_standoff"] = start_standoff(seed, standoff)
            results[name]["per_seed"] = per_seed
            flown = {k: v for k, v in per_seed.items() if v.get("seconds")}
            if flown:
                worst = max(flown, key=lambda k: flown[k]["distance_error_median"])
                results[name]["worst_seed"] = int(worst)
                results[name]["worst_distance_error_median"] = flown[worst]["distance_error_median"]
            first_tracks[name] = tracks[0]
    renderer.close()
    results = {"seconds_per_flight": seconds, "seeds": seeds, "standoff": list(standoff) if standoff else None,
               "approaches": results}
    (out / "closed_loop.json").write_text(to_json(results, indent=2) + "\n")
    (out / "closed_loop.md").write_text(table(results))
    plot_tracks(first_tracks, out / "trajectories.png")
    return results


def table(results: dict) -> str:
    start = (f", each starting {results['standoff'][0]:g}-{results['standoff'][1]:g} m from the user"
             if results.get("standoff") else "")
    lines = [f"Closed loop: {len(results['seeds'])} flights of {results['seconds_per_flight']:g} s per approach "
             f"(scripted user{start}), engaged ticks only. Errors in m and rad.", "",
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


# --- approaching a still user (the paper's Figures 6 and 7) ------------------------------------------

DISTANCE = 1.5  # m: where controller C holds the drone, in front of the face
NEAR_M, NEAR_DEG = 0.2, 10.0  # "arrived": within 0.2 m and 10 degrees of the target pose


def _world_with(user, start, seed, look_seed, clock, renderer):
    from follower.sim.devices import SimCamera, SimLink
    from follower.sim.flight import SimFlight
    from follower.sim.person import sample_look
    from follower.sim.render import Renderer

    look = sample_look(np.random.default_rng(seed if look_seed is None else look_seed), headwear="none")
    flight = SimFlight(renderer or Renderer(), look, user=user, seed=seed, start=start or (-0.5, 0.0, 1.5, 0.0))
    return Devices(SimCamera(flight, clock), SimLink(flight, clock), flight)


def approach_start(user, angle_deg: float, distance: float = DISTANCE, z: float = 1.5) -> tuple[float, float, float, float]:
    """The drone `distance` from the still user at `angle_deg` from their facing direction, facing them."""
    a = user.facing + np.radians(angle_deg)
    return (user.x + distance * np.cos(a), user.y + distance * np.sin(a), z, float(a + np.pi))


def approach_metrics(track: Track, distance: float = DISTANCE) -> dict:
    """From engagement on: time to come within NEAR_M and NEAR_DEG of the target pose (DISTANCE in front
    of the face, facing it; horizontal), the final position and yaw errors, path length, RMS jerk."""
    t = np.asarray(track.t)
    d, h = np.asarray(track.drone), np.asarray(track.head)
    on = t >= ENGAGE_AT
    t, d, h = t[on], d[on], h[on]
    target = h[:, :2] + distance * np.stack([np.cos(h[:, 3]), np.sin(h[:, 3])], axis=1)
    pos_err = np.hypot(*(d[:, :2] - target).T)
    yaw_err = np.abs((d[:, 3] - (h[:, 3] + np.pi) + np.pi) % (2 * np.pi) - np.pi)
    near = (pos_err < NEAR_M) & (np.degrees(yaw_err) < NEAR_DEG)
    jerk = d[:, :3]
    for _ in range(3):  # third derivative of position at the tick times
        jerk = np.gradient(jerk, t, axis=0)
    return {
        "time_to_target": float(t[np.argmax(near)] - ENGAGE_AT) if near.any() else None,
        "final_position_error": float(pos_err[-1]),
        "final_yaw_error_deg": float(np.degrees(yaw_err[-1])),
        "path_length": float(np.sum(np.linalg.norm(np.diff(d[:, :3], axis=0), axis=1))),
        "rms_jerk": float(np.sqrt(np.mean(np.sum(jerk**2, axis=1)))),
    }


def run_approach(policy_dirs, angles, runs: int, seconds: float, out: Path, *, user_seed: int = 1_000_001,
                 progress: bool = True) -> dict:
    """Fly C(true pose) and each policy towards a still user from each start angle: `runs` flights at
    the first angle (drone noise seeds 0..runs-1), one at the others. Writes approach.json/.md/.png and
    approach-90.png (the first angle's runs)."""
    from tqdm import tqdm

    from follower.sim.render import Renderer
    from follower.sim.vehicles.world import StillUser

    out.mkdir(parents=True, exist_ok=True)
    user = StillUser()
    named = [(REFERENCE, None)] + [(Path(p).name, p) for p in policy_dirs]
    plan = [(a, k) for i, a in enumerate(angles) for k in range(runs if i == 0 else 1)]
    renderer = Renderer()
    results, tracks = {}, {}
    try:
        with tqdm(total=len(named) * len(plan), desc="approach", unit="flight", disable=not progress) as bar:
            for name, folder in named:
                for angle, k in plan:
                    tr = fly(folder, k, seconds, renderer, user=user, start=approach_start(user, angle),
                             look_seed=user_seed)
                    tracks[(name, angle, k)] = tr
                    results.setdefault(name, {}).setdefault(f"{angle:g}", []).append(approach_metrics(tr))
                    bar.update()
    finally:
        renderer.close()
    results = {"seconds_per_flight": seconds, "angles": list(angles), "runs_first_angle": runs,
               "user_seed": user_seed, "user": {"x": user.x, "y": user.y, "facing": user.facing},
               "approaches": results}
    (out / "approach.json").write_text(to_json(results, indent=2) + "\n")
    (out / "approach.md").write_text(approach_table(results))
    plot_approach({n: {a: tracks[(n, a, 0)] for a in angles} for n, _ in named}, user, out / "approach.png",
                  "Start angles (one flight each)")
    plot_approach({n: {k: tracks[(n, angles[0], k)] for k in range(runs)} for n, _ in named}, user,
                  out / "approach-90.png", f"{runs} flights from {angles[0]:g} degrees")
    return results


def approach_table(results: dict) -> str:
    lines = [f"Approaching a still user: flights of {results['seconds_per_flight']:g} s from engagement at "
             f"{ENGAGE_AT:g} s; target {DISTANCE:g} m in front of the face, facing it. Time to target: first "
             f"time within {NEAR_M:g} m and {NEAR_DEG:g} degrees (median over runs; 'not reached' counted).", "",
             "| approach | start angle | runs | time to target (s) | final position error (m) | final yaw error (deg) "
             "| path length (m) | RMS jerk (m/s³) |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, by_angle in results["approaches"].items():
        for angle, rows in by_angle.items():
            times = [r["time_to_target"] for r in rows if r["time_to_target"] is not None]
            missed = len(rows) - len(times)
            tt = (f"{np.median(times):.1f}" if times else "-") + (f" ({missed} not reached)" if missed else "")

            def med(key):
                return f"{np.median([r[key] for r in rows]):.2f}"

            lines.append(f"| {name} | {angle} | {len(rows)} | {tt} | {med('final_position_error')} | "
                         f"{med('final_yaw_error_deg')} | {med('path_length')} | {med('rms_jerk')} |")
    return "\n".join(lines) + "\n"


def plot_approach(tracks: dict[str, dict], user, path: Path, title: str) -> None:
    """One top-view panel per approach: each flight's path with heading arrows, the user and the target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(tracks), figsize=(3.2 * len(tracks), 3.4), dpi=110, sharex=True, sharey=True)
    target = (user.x + DISTANCE * np.cos(user.facing), user.y + DISTANCE * np.sin(user.facing))
    for ax, (name, flights) in zip(np.atleast_1d(axes), tracks.items()):
        ax.plot(user.x, user.y, "o", color="tab:orange", ms=7)
        ax.arrow(user.x, user.y, 0.3 * np.cos(user.facing), 0.3 * np.sin(user.facing), color="tab:orange", width=0.02)
        ax.add_patch(plt.Circle(target, NEAR_M, fill=False, ls="--", color="grey"))
        for i, (label, tr) in enumerate(flights.items()):
            d = np.asarray(tr.drone)
            colour = plt.cm.viridis(i / max(1, len(flights) - 1) * 0.85)
            ax.plot(d[:, 0], d[:, 1], color=colour, lw=1.0, label=f"{label:g}" if isinstance(label, float) else str(label))
            step = max(1, len(d) // 12)
            ax.quiver(d[::step, 0], d[::step, 1], np.cos(d[::step, 3]), np.sin(d[::step, 3]), color=colour,
                      scale=14, width=0.007, alpha=0.7)
        ax.set_title(name, fontsize=9)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_xlabel("x (m)")
    first = np.atleast_1d(axes)[0]
    first.set_ylabel("y (m)")
    first.legend(fontsize=6, loc="lower left", title="start angle" if "angles" in title.lower() else "run",
                 title_fontsize=6)
    fig.suptitle(f"Seen from above: approaching a still user (orange), target ±{NEAR_M:g} m dashed\n{title}",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
