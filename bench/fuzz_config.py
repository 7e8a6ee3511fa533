"""Fuzz the config loader with generated configs: the long run of the test's fuzzer.

    python -m bench fuzz_config [--configs 100000] [--seed 0] [--json PATH]

tests/test_fuzz.py runs the same fuzzer (tests/config_fuzzer.py) for a few seconds, under the slow
marker; this is the longer budget (issue 10).

Each input starts from a shipped config (configs/*.toml) or the empty one, and changes one to four
numbers or booleans, found by walking the pydantic models (follower.config.config_ranges), to a
value drawn from: inside the range, on and just beyond its bounds, NaN, +-inf, huge and tiny, a
number as a string, a boolean for a number and a number for a boolean, an integer for a float and a
float for an integer, null, a list, a table; sometimes an unknown key or kind is added too. A fifth
of the inputs go through TOML text first (where `inf` and `nan` are literals). The oracle:

- crash: anything but a Config or a one-line ConfigError naming the source (must be 0);
- bypass: a value outside its range (or of the wrong type) accepted (must be 0); an accepted
  config is also checked field by field: every number finite, in range, of its type;
- hang: one parse over 1 s (must be 0).

A value inside its range may still be refused by a check across keys (a_brake <= a_max, ...): that
is counted as "refused in range", not a failure. Exit status 1 on any crash, bypass or hang.
"""

from __future__ import annotations

import argparse
import sys

from bench import positive, standalone
from tests.config_fuzzer import FIELDS, fuzz

KIND = "fuzzer"


def main(argv: list[str] | None = None) -> tuple[dict, int]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", type=positive(int), default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    counts = fuzz(args.configs, args.seed)
    elapsed, slowest = counts["seconds"], counts["slowest_s"]
    print(f"config fuzz, seed {args.seed}, {len(FIELDS)} numeric/boolean fields walked from the models")
    print(f"inputs tried:      {counts['tried']}  ({elapsed:.1f} s; {counts['via_toml']} through TOML text, "
          f"{counts['toml_rejected']} of them not TOML)")
    print(f"accepted:          {counts['accepted']}")
    print(f"refused:           {counts['refused']}  (one readable line each; {counts['refused_in_range']} with every "
          f"changed value in range: checks across keys)")
    print(f"crashes:           {counts['crashes']}")
    print(f"limits bypassed:   {counts['bypasses']}")
    print(f"hangs:             {counts['hangs']}  (slowest parse {1000 * slowest:.2f} ms)")
    figures = {f"{k}_count": v for k, v in counts.items() if k not in ("seconds", "slowest_s")}
    figures.update(fields_count=len(FIELDS), seconds_s=elapsed, slowest_parse_ms=1000 * slowest)
    return figures, 1 if counts["crashes"] or counts["bypasses"] or counts["hangs"] else 0


if __name__ == "__main__":
    sys.exit(standalone(__file__))
