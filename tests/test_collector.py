"""follower.daemon.collector: the garbage collector's time, per tick."""

import gc

from follower.daemon.collector import CollectorTimer


def test_it_reports_each_collection_once_with_its_highest_generation():
    timer = CollectorTimer()
    timer.start()
    try:
        timer.take()
        gc.collect(0)
        gc.collect(2)
        ms, generation = timer.take()
        assert ms > 0.0 and generation == 2
        assert timer.take() == (0.0, None)
    finally:
        timer.stop()
    gc.collect()
    assert timer.take() == (0.0, None)  # stopped: no longer called
    timer.stop()  # twice is harmless
