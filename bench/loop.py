"""The daemon at 30 Hz in process, flying the simulated world on the wall clock, with and without a competing load.

    nice -n 5 python -m bench loop --policy policies/a1 [--seconds 20] [--handoff-rounds 200] [--json PATH]

For each condition (no added load; one busy process pinned to the last CPU) prints, over the engaged ticks:
- tick period jitter |actual period - 1/30 s| p50/p99 (absolute deadlines: no drift);
- frame-to-command latency (capture to sent; includes the simulated camera's 60 ms pipeline latency) and
  tick-to-command (the daemon's own part) p50/p99;
- inference as the tick sees it p50/p99/max, the policy step alone in the inference thread p50/p99, and
  late inferences (past the deadline);
- CPU per tick and in % of one core, the whole process and without the simulated world (its physics and
  MuJoCo rendering run in this process, in the loop's thread, and are timed apart);
- the process's peak RSS;
- garbage collections during the flight per generation: count, median and longest (the loop's thread
  holds the interpreter meanwhile), and the objects the collector tracks at the end.
Then the inference thread hand-off on its own: the same policy step sent to a worker thread and
(a) awaited as an asyncio future (the daemon before issue 12) or (b) waited for in the loop's thread
(the daemon now), interleaved: time seen by the caller minus the step's own time.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import os
import resource
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from bench import policy_folder, positive, standalone
from follower.compose import build, open_devices
from follower.config import parse_config
from follower.core.types import IMAGE_SHAPE
from follower.daemon.app import freeze_startup_heap
from follower.daemon.clock import MonotonicClock
from follower.policy.registry import load_policy


def pct(a, q) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


class Timed:
    """Wraps a policy: records the duration of each step inside the inference thread."""

    def __init__(self, policy):
        self.policy, self.own = policy, []

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def step(self, image, odom):
        t0 = time.perf_counter()
        out = self.policy.step(image, odom)
        self.own.append(1000 * (time.perf_counter() - t0))
        return out


def cpu_timed(obj, name: str, acc: list) -> None:
    """Accumulate the thread CPU time of obj.name() calls into acc[0] (the simulated world's share)."""
    real = getattr(obj, name)

    def wrapper(*a, **kw):
        t0 = time.thread_time()
        try:
            return real(*a, **kw)
        finally:
            acc[0] += time.thread_time() - t0

    setattr(obj, name, wrapper)


def fly(folder: Path, seconds: float, freeze: bool = True) -> dict:
    policy = load_policy(folder)
    policy.warm_up()
    timed = Timed(policy)
    name = policy.name
    config = parse_config({"policies": {"dir": str(folder.parent), "load": [name], "active": name}})
    clock = MonotonicClock()
    devices = open_devices(config, clock)  # the simulated world of seed 0
    sim_cpu = [0.0]
    for method in ("advance_to", "render_delayed"):
        cpu_timed(devices.world, method, sim_cpu)
    records = []
    daemon = build(config, clock, devices, policies={name: timed}, on_tick=records.append).daemon

    if freeze:
        freeze_startup_heap()  # as `follower run` does before it flies
    collections, started = [], []

    def on_gc(phase, info):
        if phase == "start":
            started.append(time.perf_counter())
        elif started:
            collections.append((info["generation"], 1000 * (time.perf_counter() - started.pop())))

    gc.callbacks.append(on_gc)
    cpu0, wall0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    try:
        asyncio.run(daemon.fly(seconds))
    finally:
        gc.callbacks.remove(on_gc)
    cpu1, wall1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    cpu = (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime)
    engaged = [r for r in records if r.state == "engaged"]
    t = np.array([r.time for r in records])
    jitter = np.abs(np.diff(t) - daemon.period) * 1000
    latency = [(r.sent_time - r.frame_time) * 1000 for r in engaged]
    own_part = [(r.sent_time - r.time) * 1000 for r in engaged]
    seen = [r.inference_ms for r in engaged if r.inference_ms is not None]
    ticks, wall = len(records), wall1 - wall0
    figures = {
        "ticks_count": ticks, "wall_s": wall, "engaged_count": len(engaged),
        "deadline_misses_count": daemon.stats.deadline_misses, "late_inferences_count": daemon.stats.late_inferences,
        "tick_jitter_ms": {"p50": pct(jitter, 50), "p99": pct(jitter, 99)},
        "frame_to_command_ms": {"p50": pct(latency, 50), "p99": pct(latency, 99)},
        "tick_to_command_ms": {"p50": pct(own_part, 50), "p99": pct(own_part, 99)},
        "inference_seen_by_tick_ms": {"p50": pct(seen, 50), "p99": pct(seen, 99), "max": max(seen, default=float("nan"))},
        "policy_step_in_thread_ms": {"p50": pct(timed.own, 50), "p99": pct(timed.own, 99)},
        "cpu_per_tick_ms": 1000 * cpu / ticks, "cpu_pct": 100 * cpu / wall,
        "cpu_per_tick_without_sim_ms": 1000 * (cpu - sim_cpu[0]) / ticks, "cpu_without_sim_pct": 100 * (cpu - sim_cpu[0]) / wall,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    j, f, o, i, s = (figures[k] for k in ("tick_jitter_ms", "frame_to_command_ms", "tick_to_command_ms",
                                          "inference_seen_by_tick_ms", "policy_step_in_thread_ms"))
    print(f"  {ticks} ticks in {wall:.1f} s ({len(engaged)} engaged), deadline misses {daemon.stats.deadline_misses}, "
          f"late inferences {daemon.stats.late_inferences}")
    print(f"  tick period jitter    p50 {j['p50']:6.2f} ms  p99 {j['p99']:6.2f} ms")
    print(f"  frame-to-command      p50 {f['p50']:6.2f} ms  p99 {f['p99']:6.2f} ms  (includes 60 ms simulated camera latency)")
    print(f"  tick-to-command       p50 {o['p50']:6.2f} ms  p99 {o['p99']:6.2f} ms")
    print(f"  inference (tick)      p50 {i['p50']:6.2f} ms  p99 {i['p99']:6.2f} ms  max {i['max']:6.2f} ms")
    print(f"  policy step (thread)  p50 {s['p50']:6.2f} ms  p99 {s['p99']:6.2f} ms")
    print(f"  CPU per tick {figures['cpu_per_tick_ms']:.2f} ms ({figures['cpu_pct']:.1f}% of one core); without the simulated "
          f"world {figures['cpu_per_tick_without_sim_ms']:.2f} ms ({figures['cpu_without_sim_pct']:.1f}%)")
    print(f"  peak RSS {figures['peak_rss_mib']:.0f} MiB")
    figures["gc"] = {}
    for gen in range(3):
        d = [ms for g, ms in collections if g == gen]
        figures["gc"][f"generation {gen}"] = {"collections_count": len(d), "p50_ms": pct(d, 50), "max_ms": max(d, default=float("nan"))}
        print(f"  gc generation {gen}: {len(d)} collections" + (f", p50 {pct(d, 50):.2f} ms, max {max(d):.2f} ms" if d else ""))
    t0 = time.perf_counter()
    gc.collect()
    full = 1000 * (time.perf_counter() - t0)
    figures.update(tracked_objects_count=len(gc.get_objects()), frozen_objects_count=gc.get_freeze_count(),
                   full_collection_ms=full)
    print(f"  objects tracked by the collector at the end {len(gc.get_objects())} (frozen {gc.get_freeze_count()}); "
          f"a full collection then took {full:.2f} ms")
    gc.unfreeze()
    return figures


def spin_on_last_cpu() -> subprocess.Popen:
    """The competing load: a process spinning on the last CPU at nice 0, whatever this process runs at."""
    last = max(os.sched_getaffinity(0))

    def pin_at_nice_0():
        os.sched_setaffinity(0, {last})
        os.setpriority(os.PRIO_PROCESS, 0, 0)

    return subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=pin_at_nice_0)


def handoff(folder: Path, rounds: int) -> dict:
    policy = load_policy(folder)
    policy.warm_up()
    image = np.full(IMAGE_SHAPE, 128, dtype=np.uint8)
    executor = ThreadPoolExecutor(max_workers=1)

    def step():
        t0 = time.perf_counter()
        policy.step(image, (0.0, 0.0))
        return time.perf_counter() - t0

    async def run():
        extra = {"awaited future": [], "blocking wait": []}
        for i in range(rounds):
            for name in (list(extra) if i % 2 else list(extra)[::-1]):
                t0 = time.perf_counter()
                future = executor.submit(step)
                if name == "awaited future":
                    own = await asyncio.wait_for(asyncio.wrap_future(future), timeout=1.0)
                else:
                    own = future.result(timeout=1.0)
                extra[name].append(1000 * (time.perf_counter() - t0 - own))
                await asyncio.sleep(0.005)  # the loop idles between ticks, as in the daemon
        return extra

    extra = asyncio.run(run())
    executor.shutdown()
    for name, values in extra.items():
        print(f"  {name:15s} hand-off p50 {pct(values, 50):6.3f} ms  p99 {pct(values, 99):6.3f} ms  max {max(values):6.3f} ms")
    return {name: {"p50_ms": pct(v, 50), "p99_ms": pct(v, 99), "max_ms": max(v)} for name, v in extra.items()}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=policy_folder, default="policies/a1", help="a policy folder")
    parser.add_argument("--seconds", type=positive(float, high=3600.0), default=20.0, help="per condition")
    parser.add_argument("--handoff-rounds", type=int, default=200, help="0: skip")
    parser.add_argument("--no-freeze", action="store_true",
                        help="leave the start-up heap in the garbage collector (the daemon before it froze it)")
    args = parser.parse_args(argv)
    figures = {}
    load = lambda: " ".join(f"{x:.2f}" for x in os.getloadavg())  # noqa: E731
    print(f"policy {args.policy}, {os.cpu_count()} CPUs, nice {os.getpriority(os.PRIO_PROCESS, 0)}, load average {load()}")
    for label, competing in (("no added load", False), ("one busy process on the last CPU", True)):
        spinner = spin_on_last_cpu() if competing else None
        try:
            print(f"\n{label} (load average {load()})")
            figures[label] = fly(args.policy, args.seconds, freeze=not args.no_freeze)
        finally:
            if spinner is not None:
                spinner.kill()
                spinner.wait()
    if args.handoff_rounds > 0:
        print(f"\nhand-off, {args.handoff_rounds} rounds each, interleaved (load average {load()})")
        figures["hand-off"] = handoff(args.policy, args.handoff_rounds)
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
