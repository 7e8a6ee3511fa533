"""The fuzzers as tests: a run of each must find nothing. The config fuzzer's short run always, the
longer runs under the slow marker (the longest: `python -m bench fuzz_config`, `python -m bench
fuzz_console`)."""

import pytest

from tests.config_fuzzer import FIELDS, fuzz


def _finds_nothing(configs: int, seed: int) -> None:
    counts = fuzz(configs, seed=seed)
    assert counts["tried"] == configs and len(FIELDS) > 50
    assert counts["crashes"] == 0 and counts["bypasses"] == 0 and counts["hangs"] == 0, counts
    # The generator reaches both sides: configs accepted, and refused with one readable line.
    assert counts["accepted"] > configs // 20 and counts["refused"] > configs // 2 and counts["via_toml"] > configs // 20, counts


def test_generated_configs_neither_crash_nor_bypass_a_limit_nor_hang():
    _finds_nothing(3000, seed=11)


@pytest.mark.slow
def test_many_more_generated_configs_find_nothing_either():
    _finds_nothing(60_000, seed=12)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_fuzzed_console_answers_everything_while_the_daemon_flies():
    from follower.testing import fuzz_console

    run = fuzz_console(1500, clients=16, rate_hz=30.0, seed=3, hang_s=5.0)
    r = run.result
    assert run.crashes == 0 and r, "the daemon's run() raised or ended before the fuzzer was done"
    assert r["hangs"] == 0 and r["malformed"] == 0, r
    assert r["answered"] + r["dropped_by_design"] == r["tried"] == 1500
    assert len(r["categories"]) >= 8  # every kind of input was generated
    ticks = [t for t in run.times if r["t0"] <= t <= r["t1"]]
    assert len(ticks) > 0.8 * 30.0 * r["seconds"], f"{len(ticks)} ticks in {r['seconds']:.1f} s"  # a loaded machine: 80 %
