"""follower.daemon.clock.MonotonicClock: the tick's wake-ups on the wall clock."""

import asyncio
import time

from follower.daemon.clock import MonotonicClock


def test_sleep_until_never_returns_before_its_time():
    clock = MonotonicClock()

    async def main():
        woke = []
        t = clock.now()
        for k in range(1, 31):
            target = t + k / 300  # inside and beyond the margin the thread sleeps
            await clock.sleep_until(target)
            woke.append(clock.now() - target)
        return woke

    assert min(asyncio.run(main())) >= 0.0


def test_a_time_already_past_returns_at_once_and_still_lets_other_tasks_run():
    clock = MonotonicClock()
    ran = []

    async def other():
        ran.append(clock.now())

    async def main():
        task = asyncio.create_task(other())
        t0 = time.monotonic()
        await clock.sleep_until(t0 - 1.0)
        waited = time.monotonic() - t0
        await task
        return waited

    assert asyncio.run(main()) < 0.5 and ran  # no sleep to speak of, and the other task ran


def test_other_tasks_run_while_the_loop_sleeps_to_the_margin():
    clock = MonotonicClock()
    beats = []

    async def heartbeat():
        while True:
            beats.append(time.monotonic())
            await asyncio.sleep(0.005)

    async def main():
        task = asyncio.create_task(heartbeat())
        await clock.sleep_until(clock.now() + 0.1)
        task.cancel()

    asyncio.run(main())
    assert len(beats) >= 5  # the loop was free for most of the 100 ms
