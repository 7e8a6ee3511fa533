"""How late the daemon's tick wakes after its deadline: asyncio.sleep alone against MonotonicClock.sleep_until.

    python -m bench wakeup [--ticks 300] [--rounds 2] [--json PATH]

Each round runs `--ticks` 30 Hz deadlines with each, alternating; prints lateness p50/p99/max.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time

import numpy as np

from bench import positive, standalone
from follower.core.motion import CONTROL_PERIOD
from follower.daemon.clock import MonotonicClock


async def lateness(ticks: int, sleep) -> np.ndarray:
    late = []
    t = time.monotonic() + 0.05
    for _ in range(ticks):
        t += CONTROL_PERIOD
        await sleep(t)
        late.append(1000.0 * (time.monotonic() - t))
    return np.array(late)


async def asyncio_sleep(t: float) -> None:
    await asyncio.sleep(max(0.0, t - time.monotonic()))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=positive(int), default=300)
    parser.add_argument("--rounds", type=positive(int), default=2)
    args = parser.parse_args(argv)
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}, nice {os.getpriority(os.PRIO_PROCESS, 0)}")
    print("| wake-up | round | late p50 | p99 | max |\n| --- | --- | --- | --- | --- |")
    sleepers = {"asyncio.sleep": asyncio_sleep, "MonotonicClock.sleep_until": MonotonicClock().sleep_until}
    figures = {name: {"late_p50_ms": [], "late_p99_ms": [], "late_max_ms": []} for name in sleepers}  # one per round
    for r in range(args.rounds):
        for name, sleep in sleepers.items():
            late = asyncio.run(lateness(args.ticks, sleep))
            p50, p99, top = np.percentile(late, [50, 99, 100])
            print(f"| {name} | {r + 1} | {p50:.3f} ms | {p99:.3f} ms | {top:.3f} ms |")
            for key, value in zip(figures[name], (p50, p99, top)):
                figures[name][key].append(float(value))
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
