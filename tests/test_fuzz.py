"""The fuzzers as tests: a short run of each must find nothing. Each takes a few seconds, under the slow
marker; the longer budget is the benchmark's (`python -m bench fuzz_config --configs 100000`,
`python -m bench fuzz_console --requests 100000`), which runs the same fuzzer."""

import pytest

from tests.config_fuzzer import FIELDS, fuzz


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_generated_configs_neither_crash_nor_bypass_a_limit_nor_hang():
    configs = 20_000  # about 2 s
    counts = fuzz(configs, seed=11)
    assert counts["tried"] == configs and len(FIELDS) > 50
    assert counts["crashes"] == 0 and counts["bypasses"] == 0 and counts["hangs"] == 0, counts
    # The generator reaches both sides: configs accepted, and refused with one readable line.
    assert counts["accepted"] > configs // 20 and counts["refused"] > configs // 2 and counts["via_toml"] > configs // 20, counts


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_fuzzed_console_answers_everything_while_the_daemon_flies():
    from follower.testing import fuzz_console

    requests = 1200  # at most MAX_PER_POLL (16) a tick at 30 Hz: about 3 s, and a second to start
    run = fuzz_console(requests, clients=16, rate_hz=30.0, seed=3, hang_s=5.0)
    r = run.result
    assert run.crashes == 0 and r, "the daemon's run() raised or ended before the fuzzer was done"
    assert r["hangs"] == 0 and r["malformed"] == 0, r
    assert r["answered"] + r["dropped_by_design"] == r["tried"] == requests
    assert len(r["categories"]) >= 8  # every kind of input was generated
    ticks = [t for t in run.times if r["t0"] <= t <= r["t1"]]
    assert len(ticks) > 0.8 * 30.0 * r["seconds"], f"{len(ticks)} ticks in {r['seconds']:.1f} s"  # a loaded machine: 80 %
