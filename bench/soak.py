"""Soak: a long hardware-in-the-loop flight with a moving user, and what it did to the daemon.

    python -m bench soak [--protocol ardupilot|px4|bebop] [--minutes 30] [--policy a1|FOLDER] [--out runs/soak]
        [--vehicle-nice N] [--busy] [--clock-rate R] [--json PATH]

The daemon (`follower run`) flies a simulated vehicle over its real protocol, the camera streamed with
render-time codes (RTSP, or RTP/SDP for the Bebop), while the scripted user walks, sidesteps, turns and
steps towards the drone in a 24 s cycle. Every second it samples the daemon's console status, the
vehicle's truth and both processes' resident memory. At the end it reads the daemon's flight log and
prints (and writes to OUT/soak.json, OUT/soak.md, OUT/soak.png, with the flight log as OUT/flight.mcap):

- ticks, deadline misses, late inferences, and every supervisor transition (time, from, to, why);
- the daemon process's CPU time over the flight, in % of one core (H.264 decoding included);
- tick jitter (how late each tick started after its 30 Hz deadline), inference time, frame age at the tick, and glass-to-command
  latency (the frame's render time, decoded from its time code, to the command leaving the daemon; both
  on this host's monotonic clock) as p50 / p99 / max;
- memory: the daemon's and the vehicle's RSS at the start, the end and its peak, and the daemon's growth
  per hour fitted over the second half of the flight (after caches have warmed);
- flight quality: the distance and azimuth errors of the user from the vehicle's truth;
- the garbage collector in the daemon (the flight log's gc_ms): collections per generation, median and longest;
- the daemon's journal lines on its late steps (how long each took, how much of it computing);
- every late inference and every tick that started over 5 ms late: when, its gc_ms, and which
  threads of the daemon and the vehicle (and their children) ran most in the 0.2 s before it, and which
  of the daemon's threads waited for a CPU (a 20 Hz sampler of /proc/.../schedstat).

`--busy` adds the competing load: one process spinning on the last CPU at nice 0. `--clock-rate R` runs the
MAVLink vehicle's clock at R of the wall clock (PX4 SIH under load: 0.990-0.994); the report counts the
holds for stale odometry (`stale_odometry_holds`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench import need_gstreamer, positive, shipped_policy, standalone
from bench.loop import spin_on_last_cpu
from follower.core.jsonable import to_json
from follower.daemon.flightlog import read_flight
from tests.hil.conftest import VEHICLE_SETUP, start_daemon, start_vehicle
from tests.hil.test_vehicles import take_off_and_engage


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process so far (/proc/PID/stat), s."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def process_tree(pid: int) -> list[int]:
    """Process `pid` and all its descendants (/proc)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            children.setdefault(int(stat.read_text().rsplit(")", 1)[1].split()[1]), []).append(int(stat.parent.name))
        except (OSError, ValueError, IndexError):
            continue
    tree, todo = [], [pid]
    while todo:
        p = todo.pop()
        tree.append(p)
        todo += children.get(p, [])
    return tree


def renice_tree(pid: int, nice: int) -> int:
    """Set the niceness of every thread of process `pid` and of its descendants; returns how many threads."""
    n = 0
    for p in process_tree(pid):
        for task in Path(f"/proc/{p}/task").glob("[0-9]*"):
            try:  # Linux: PRIO_PROCESS on a thread id sets that thread only
                os.setpriority(os.PRIO_PROCESS, int(task.name), nice)
                n += 1
            except OSError:
                continue
    return n


class CpuSampler(threading.Thread):
    """Every `period` s, for each thread of the given processes and their children, its CPU time and its
    time runnable but waiting for a CPU so far (/proc/.../schedstat, ns), and the whole machine's CPU
    (/proc/stat): who ran, and who waited, when the daemon was late. Runs at nice 5."""

    def __init__(self, pids: dict[str, int], period: float = 0.05) -> None:
        super().__init__(daemon=True)
        self.pids, self.period = pids, period
        self.names: dict[str, int] = {"machine": 0, "steal": 1}  # then "process:pid/thread[tid]" -> column
        self.rows: list[tuple[float, np.ndarray, np.ndarray]] = []  # (monotonic, on CPU s, waiting s)
        self._halt = threading.Event()
        self._tasks: list[tuple[str, Path]] = []

    def _discover(self) -> None:
        self._tasks = []
        for label, pid in self.pids.items():
            for p in process_tree(pid):
                for task in Path(f"/proc/{p}/task").glob("[0-9]*"):
                    try:
                        name = (task / "comm").read_text().strip()
                    except OSError:
                        continue
                    self._tasks.append((f"{label}:{p}/{name}[{task.name}]", task / "schedstat"))

    def _sample(self) -> tuple[np.ndarray, np.ndarray]:
        for name, _ in self._tasks:
            self.names.setdefault(name, len(self.names))
        on_cpu, waiting = np.full(len(self.names), np.nan), np.full(len(self.names), np.nan)
        try:  # the machine: user + nice + system over all CPUs, and the time the hypervisor took (steal)
            fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
            on_cpu[0] = sum(map(int, fields[1:4])) / os.sysconf("SC_CLK_TCK")
            on_cpu[1] = int(fields[8]) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            pass
        for name, path in self._tasks:
            try:
                ran, waited = path.read_text().split()[:2]
            except (OSError, ValueError):
                continue
            on_cpu[self.names[name]], waiting[self.names[name]] = int(ran) / 1e9, int(waited) / 1e9
        return on_cpu, waiting

    def run(self) -> None:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 5)  # below the daemon and the vehicle
        while not self._halt.wait(self.period):
            if len(self.rows) % 100 == 0:  # threads come and go
                self._discover()
            self.rows.append((time.monotonic(), *self._sample()))

    def stop(self) -> None:
        self._halt.set()
        self.join()

    def around(self, t: float, window: float = 0.2, top: int = 4) -> dict:
        """In the `window` s before monotonic time t (ms): the machine's CPU, the `top` threads by CPU,
        and the daemon's threads by time spent waiting for a CPU."""
        rows = [r for r in self.rows if t - window <= r[0] <= t + self.period]
        if len(rows) < 2:
            return {}
        (_, cpu_a, wait_a), (_, cpu_b, wait_b) = rows[0], rows[-1]
        n = min(len(cpu_a), len(cpu_b))
        names = sorted(self.names, key=self.names.get)[:n]
        cpu, wait = 1000.0 * (cpu_b[:n] - cpu_a[:n]), 1000.0 * (wait_b[:n] - wait_a[:n])
        ran = sorted(((k, float(v)) for k, v in zip(names[2:], cpu[2:]) if v > 0.05), key=lambda kv: -kv[1])
        waited = sorted(((k, float(v)) for k, v in zip(names[2:], wait[2:]) if k.startswith("daemon") and v > 0.05),
                        key=lambda kv: -kv[1])
        return {"machine_ms": float(cpu[0]), "steal_ms": float(cpu[1]), "ran_ms": ran[:top], "daemon_waited_ms": waited[:top]}


def percentiles(values) -> dict:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if not len(v):
        return {"n": 0}
    return {"n": int(len(v)), "p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def read_log(folder: Path) -> tuple[list[dict], list[dict]]:
    logs = sorted(folder.glob("**/*.mcap"), key=lambda p: p.stat().st_mtime)
    if not logs:
        raise SystemExit(f"no flight log under {folder}")
    ticks, transitions = [], []
    for topic, _, message in read_flight(logs[-1], decode_frames=False):
        if topic == "/tick":
            ticks.append(message)
        elif topic == "/transition":
            transitions.append(message)
    return ticks, transitions


def growth_per_hour(samples: list[tuple[float, float]]) -> float | None:
    """MB per hour, a line fitted to the second half of (seconds, MB) samples."""
    half = [(t, m) for t, m in samples[len(samples) // 2:] if m is not None]
    if len(half) < 10:
        return None
    t, m = np.array(half).T
    return float(np.polyfit(t, m, 1)[0] * 3600.0)


def soak(protocol: str, minutes: float, policy: str, out: Path, tmp: Path, vehicle_nice: int | None = None,
         busy: bool = False, clock_rate: float | None = None) -> dict:
    setup = VEHICLE_SETUP.get(protocol, ())
    if clock_rate is not None:
        setup = (*setup, "--clock-rate", str(clock_rate))
    vehicle = start_vehicle(protocol, tmp, setup=setup)
    folder = Path(policy)
    if (folder / "policy.toml").is_file():  # a policy folder anywhere (runs/perf/a1-int8), not a shipped name
        daemon = start_daemon(vehicle, tmp, folder.name, folder.resolve().parent)
    else:
        daemon = start_daemon(vehicle, tmp, policy)
    samples = []  # (t, daemon MB, vehicle MB, distance error, azimuth error, state)
    sampler = CpuSampler({"daemon": daemon.process.proc.pid, "vehicle": vehicle.process.proc.pid})
    spinner = None
    try:
        take_off_and_engage(vehicle, daemon)
        if busy:
            spinner = spin_on_last_cpu()
        sampler.start()
        if vehicle_nice is not None:  # now: its camera server has started
            print(f"  vehicle: {renice_tree(vehicle.process.proc.pid, vehicle_nice)} threads at nice {vehicle_nice}")
        start = daemon.status()
        t0 = time.monotonic()
        cpu0 = cpu_seconds(daemon.process.proc.pid)
        end = t0 + minutes * 60.0
        next_report = t0 + 60.0
        while time.monotonic() < end:
            truth = vehicle.state()
            status = daemon.status()
            samples.append((time.monotonic() - t0, rss_mb(daemon.process.proc.pid), rss_mb(vehicle.process.proc.pid),
                            truth["errors"]["distance"], truth["errors"]["azimuth"], status["state"]))
            if time.monotonic() >= next_report:
                print(f"  {(time.monotonic() - t0) / 60:5.1f} min: {status['ticks'] - start['ticks']} ticks, "
                      f"state {status['state']}, daemon {samples[-1][1]:.0f} MB", flush=True)
                next_report += 60.0
            time.sleep(1.0)
        final = daemon.status()
        cpu = (cpu_seconds(daemon.process.proc.pid) or 0.0) - (cpu0 or 0.0)
        flown = time.monotonic() - t0
    finally:
        if sampler.is_alive():
            sampler.stop()
        if spinner is not None:
            spinner.kill()
            spinner.wait()
        daemon.process.stop()
        vehicle.process.stop()
    late_steps = [line.split("WARNING", 1)[-1].strip(" :") for line in daemon.process.log.read_text(errors="replace").splitlines()
                  if "late step" in line]
    ticks, transitions = read_log(tmp / "flights")
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(sorted((tmp / "flights").glob("**/*.mcap"), key=lambda p: p.stat().st_mtime)[-1], out / "flight.mcap")
    engaged = [t for t in ticks if t["state"] == "engaged"]
    collections = {g: [t["gc_ms"] for t in ticks if t.get("gc_generation") == g] for g in (0, 1, 2)}
    stalls = [t for t in ticks if "output_late" in t["faults"] or t["late_ms"] > 5.0]
    daemon_mb = [(s[0], s[1]) for s in samples]
    vehicle_mb = [(s[0], s[2]) for s in samples]
    err = np.array([(s[3], s[4]) for s in samples if s[5] == "engaged"], dtype=float)
    report = {
        "protocol": protocol,
        "policy": policy,
        "minutes": minutes,
        "ticks": final["ticks"] - start["ticks"],
        "deadline_misses": final["deadline_misses"] - start["deadline_misses"],
        "late_inferences": final["late_inferences"] - start["late_inferences"],
        # The whole daemon process: tick, inference, H.264 decoding, link, flight log.
        "daemon_cpu_percent_of_one_core": 100.0 * cpu / flown,
        "engaged_fraction": float(np.mean([s[5] == "engaged" for s in samples])) if samples else 0.0,
        "tick_jitter_ms": percentiles(t["late_ms"] for t in ticks),  # start after the deadline
        "inference_ms": percentiles(t["inference_ms"] for t in engaged),
        "inference_cpu_ms": percentiles(t.get("inference_cpu_ms") for t in engaged),  # the thread's CPU for it
        "frame_age_ms": percentiles(1000.0 * t["frame_age"] for t in engaged if t["frame_age"] is not None),
        "glass_to_command_ms": percentiles(1000.0 * (t["sent_time"] - t["frame_time"]) for t in engaged
                                           if t["command"] is not None and t["frame_time"] is not None),
        "rss_mb": {
            "daemon": {"start": daemon_mb[0][1], "end": daemon_mb[-1][1], "max": max(m for _, m in daemon_mb if m),
                       "growth_mb_per_hour": growth_per_hour(daemon_mb)},
            "vehicle": {"start": vehicle_mb[0][1], "end": vehicle_mb[-1][1], "max": max(m for _, m in vehicle_mb if m)},
        } if samples else {},
        "distance_error_m": percentiles(err[:, 0]) if len(err) else {"n": 0},
        "azimuth_error_deg": percentiles(np.degrees(err[:, 1])) if len(err) else {"n": 0},
        "busy_competitor": busy,
        "late_steps": late_steps,  # the daemon's journal lines: how long each late step took, how much computing
        "gc_ms": {f"generation {g}": percentiles(v) for g, v in collections.items()},
        # Late inferences and late tick starts: when (from the first tick), and who was running just before.
        "stalls": [{"time": t["time"] - ticks[0]["time"], "late_inference": "output_late" in t["faults"],
                    "late_ms": t["late_ms"], "gc_ms": t.get("gc_ms"),
                    "cpu_before": sampler.around(t["time"])} for t in stalls],
        # Transition times from the flight log's first tick (the daemon's clock is the host's monotonic one).
        "transitions": [{"time": t.get("time") - ticks[0]["time"], "from": t.get("source"), "to": t.get("target"),
                         "reason": t.get("reason")} for t in transitions],
        "stale_odometry_holds": sum(t.get("target") == "hold" and "odometry" in (t.get("reason") or "")
                                    and " old" in (t.get("reason") or "") for t in transitions),
        "clock_rate": clock_rate,
    }
    (out / "soak.json").write_text(to_json(report, indent=2) + "\n")
    (out / "soak.md").write_text(markdown(report))
    plot(samples, out / "soak.png", protocol)
    return report


def _p(d: dict, unit: str) -> str:
    return "n/a" if not d.get("n") else f"{d['p50']:.1f} / {d['p99']:.1f} / {d['max']:.1f} {unit}"


def markdown(r: dict) -> str:
    rss = r["rss_mb"]
    growth = rss["daemon"]["growth_mb_per_hour"] if rss else None
    lines = [
        f"Soak: {r['minutes']:g} min of {r['protocol']} HIL flight with policy {r['policy']}, moving user.", "",
        "| figure | value |", "| --- | --- |",
        f"| ticks | {r['ticks']} |",
        f"| deadline misses | {r['deadline_misses']} |",
        f"| late inferences | {r['late_inferences']} |",
        f"| engaged (share of samples) | {100 * r['engaged_fraction']:.1f} % |",
        f"| daemon CPU (whole process, H.264 decoding included) | {r['daemon_cpu_percent_of_one_core']:.1f} % of one core |",
        f"| tick jitter p50 / p99 / max | {_p(r['tick_jitter_ms'], 'ms')} |",
        f"| inference p50 / p99 / max | {_p(r['inference_ms'], 'ms')} |",
        f"| of which the inference thread computing p50 / p99 / max | {_p(r['inference_cpu_ms'], 'ms')} |",
        f"| frame age at the tick p50 / p99 / max | {_p(r['frame_age_ms'], 'ms')} |",
        f"| glass to command p50 / p99 / max | {_p(r['glass_to_command_ms'], 'ms')} |",
    ]
    if rss:
        d, v = rss["daemon"], rss["vehicle"]
        lines += [f"| daemon RSS start / end / max | {d['start']:.0f} / {d['end']:.0f} / {d['max']:.0f} MB |",
                  f"| daemon RSS growth (second half) | {'n/a' if growth is None else f'{growth:+.1f} MB/h'} |",
                  f"| vehicle RSS start / end / max | {v['start']:.0f} / {v['end']:.0f} / {v['max']:.0f} MB |"]
    lines += [f"| distance error p50 / p99 / max | {_p(r['distance_error_m'], 'm')} |",
              f"| azimuth error p50 / p99 / max | {_p(r['azimuth_error_deg'], 'deg')} |", "",
              f"Supervisor transitions ({len(r['transitions'])}; holds for stale odometry: {r['stale_odometry_holds']}):", ""]
    lines += [f"- {t['time']:.2f} s: {t['from']} -> {t['to']} ({t['reason']})" for t in r["transitions"]]
    lines += ["", "Garbage collections in the daemon (ms, from the flight log):", ""]
    lines += [f"- {g}: {d['n']} collections" + (f", p50 {d['p50']:.2f}, max {d['max']:.2f}" if d["n"] else "")
              for g, d in r["gc_ms"].items()]
    lines += ["", "The daemon's journal on its late steps:", ""] + [f"- {line}" for line in r["late_steps"] or ["(none)"]]
    lines += ["", f"Late inferences and ticks started over 5 ms late ({len(r['stalls'])}):", ""]
    lines += [f"- {t['time']:.2f} s: {'late inference' if t['late_inference'] else 'late tick'}, tick {t['late_ms']:.1f} ms "
              f"late, gc {t['gc_ms']:.2f} ms; in the 0.2 s before, the machine ran {t['cpu_before'].get('machine_ms', 0):.0f} ms "
              f"(hypervisor steal {t['cpu_before'].get('steal_ms', 0):.0f} ms); "
              "on CPU: " + ", ".join(f"{k} {ms:.1f}" for k, ms in t["cpu_before"].get("ran_ms", []))
              + "; daemon threads waiting for a CPU: " + ", ".join(f"{k} {ms:.1f}" for k, ms in t["cpu_before"].get("daemon_waited_ms", []))
              for t in r["stalls"]]
    return "\n".join(lines) + "\n"


def plot(samples, path: Path, protocol: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not samples:
        return
    t = np.array([s[0] for s in samples]) / 60.0
    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 4.5), dpi=110, sharex=True)
    a.plot(t, [s[1] for s in samples], label="daemon")
    a.plot(t, [s[2] for s in samples], label="vehicle (renderer, encoder)")
    a.set_ylabel("RSS (MB)")
    a.legend(fontsize=7)
    b.plot(t, [s[3] for s in samples], lw=0.6)
    b.set_ylabel("distance error (m)")
    b.set_xlabel("minutes")
    fig.suptitle(f"Soak, {protocol}: memory and station keeping", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def figures_of(report: dict) -> dict:
    """The report's figures, each with its unit in its key (soak.json keeps the report as it is)."""
    keep = ("tick_jitter_ms", "inference_ms", "inference_cpu_ms", "frame_age_ms", "glass_to_command_ms", "rss_mb",
            "distance_error_m", "azimuth_error_deg", "gc_ms", "engaged_fraction")
    return {**{f"{k}_count": report[k] for k in ("ticks", "deadline_misses", "late_inferences", "stale_odometry_holds")},
            "daemon_cpu_pct": report["daemon_cpu_percent_of_one_core"], **{k: report[k] for k in keep},
            "transitions_count": len(report["transitions"]), "stalls_count": len(report["stalls"])}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--protocol", default="ardupilot", choices=["ardupilot", "px4", "bebop"])
    parser.add_argument("--minutes", type=positive(float, high=24 * 60.0), default=30.0)
    parser.add_argument("--policy", type=shipped_policy, default="a1", help="a shipped policy's name, or a policy folder")
    parser.add_argument("--out", type=Path, default=Path("runs/soak"))
    parser.add_argument("--vehicle-nice", type=int, help="niceness of the simulated vehicle (renderer, encoder) once "
                        "flying; by default it inherits this process's, as the daemon does")
    parser.add_argument("--busy", action="store_true", help="a competing load: one process spinning on the last CPU")
    parser.add_argument("--clock-rate", type=positive(float, high=2.0),
                        help="MAVLink: the vehicle clock's rate against the wall clock")
    args = parser.parse_args(argv)
    need_gstreamer()
    with tempfile.TemporaryDirectory() as tmp:
        report = soak(args.protocol, args.minutes, args.policy, args.out, Path(tmp), args.vehicle_nice, args.busy,
                      args.clock_rate)
    print(markdown(report))
    print(json.dumps({k: report[k] for k in ("ticks", "deadline_misses", "late_inferences", "stale_odometry_holds")}))
    return figures_of(report)


if __name__ == "__main__":
    sys.exit(standalone(__file__))
