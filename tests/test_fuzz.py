"""The fuzzers as tests: a run of each must find nothing. A short run always; a longer one under the
slow marker (the longest runs are `python -m bench fuzz_config` and `python -m bench fuzz_console`)."""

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
