"""follower.daemon.clock.MonotonicClock: the tick's wake-ups on the wall clock."""

import asyncio
import time

from follower.daemon.clock import Bell, MonotonicClock, VirtualClock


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


def test_a_bell_wakes_a_sleep_at_once_and_a_ring_before_the_sleep_is_not_lost():
    clock = MonotonicClock()
    bell = Bell()

    async def main():
        asyncio.get_running_loop().call_later(0.01, bell.ring)
        t0 = time.monotonic()
        await clock.sleep_until(t0 + 5.0, bell)
        woke = time.monotonic() - t0
        assert bell.take() and not bell.rung
        bell.ring()  # while nobody sleeps: the next sleep returns at once
        t1 = time.monotonic()
        await clock.sleep_until(t1 + 5.0, bell)
        return woke, time.monotonic() - t1, bell.take()

    woke, again, rung = asyncio.run(main())
    assert woke < 2.0 and again < 2.0 and rung
    # Not rung: it sleeps to its time, as without a bell.
    assert asyncio.run(_sleep_unrung(clock)) >= 0.0


async def _sleep_unrung(clock):
    target = clock.now() + 0.02
    await clock.sleep_until(target, Bell())
    return clock.now() - target


def test_on_the_virtual_clock_a_ring_runs_its_sleeper_before_time_moves_on():
    """The camera rings at t=1 and sleeps to t=2 at once: the tick it woke must see t=1, not 2."""
    clock = VirtualClock(0.0)
    bell = Bell()
    seen = []

    async def camera():
        await clock.sleep_until(1.0)
        bell.ring()
        await clock.sleep_until(2.0)

    async def tick():
        await clock.sleep_until(10.0, bell)
        seen.append((clock.now(), bell.take()))
        await clock.sleep_until(10.0, bell)  # nothing rings any more: the watchdog time
        seen.append((clock.now(), bell.take()))

    async def main():
        await asyncio.gather(camera(), tick())

    asyncio.run(main())
    assert seen == [(1.0, True), (10.0, False)]
