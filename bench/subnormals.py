"""Subnormal weights in ONNX files, and what flushing them to zero does to the run time.

    nice -n 5 python -m bench subnormals policies/a1/m1.onnx policies/a2/m2.onnx [--rounds 300] [--json PATH]

For each file: how many float32 weights are subnormal (0 < |w| < 1.2e-38), then batch 1 on one thread,
the file as it is and a copy with those weights set to zero (what `follower export` writes since
follower.learn.export.flush_subnormals), interleaved in the same process: p50 / p99 and the largest
output difference on random frames. A file exported since then has nothing to flush (ratio ~1).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import onnx_file, positive, standalone
from follower.learn.export import flush_subnormals
from follower.policy.onnx import session


def float_weights(path: Path) -> int:
    import onnx
    from onnx import numpy_helper

    return sum(a.size for a in map(numpy_helper.to_array, onnx.load(str(path)).graph.initializer) if a.dtype == np.float32)


def feeds_for(sess, rng) -> dict:
    out = {}
    for i in sess.get_inputs():
        if i.name == "image":
            out[i.name] = rng.integers(0, 256, (1, 60, 108, 3), dtype=np.uint8)
        else:
            out[i.name] = rng.normal(0, 0.5, (1, i.shape[1])).astype(np.float32)
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+", type=onnx_file)
    parser.add_argument("--rounds", type=positive(int), default=300)
    args = parser.parse_args(argv)
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    rng = np.random.default_rng(0)
    figures = {}
    with tempfile.TemporaryDirectory() as tmp:
        for path in args.models:
            total = float_weights(path)
            flushed = Path(tmp) / path.name
            flushed.write_bytes(path.read_bytes())
            small = flush_subnormals(flushed)
            sessions = {"as is": session(path), "flushed": session(flushed)}
            feeds = feeds_for(sessions["as is"], rng)
            times = {k: [] for k in sessions}
            for s in sessions.values():
                for _ in range(20):
                    s.run(None, feeds)
            for r in range(args.rounds):
                for k in (list(sessions) if r % 2 else list(sessions)[::-1]):
                    t0 = time.perf_counter()
                    sessions[k].run(None, feeds)
                    times[k].append(1000 * (time.perf_counter() - t0))
            diff = max(float(np.abs(sessions["as is"].run(None, f)[0] - sessions["flushed"].run(None, f)[0]).max())
                       for f in (feeds_for(sessions["as is"], rng) for _ in range(8)))
            p = {k: (np.percentile(v, 50), np.percentile(v, 99)) for k, v in times.items()}
            print(f"{path}: {small} of {total} weights subnormal ({100 * small / total:.1f} %); "
                  f"as is p50 {p['as is'][0]:.2f} p99 {p['as is'][1]:.2f} ms, flushed p50 {p['flushed'][0]:.2f} "
                  f"p99 {p['flushed'][1]:.2f} ms ({p['as is'][0] / p['flushed'][0]:.2f}x); max |diff| {diff:.2g}")
            figures[str(path)] = {"subnormal_count": small, "float_weights_count": total, "subnormal_pct": 100 * small / total,
                                  "as_is_p50_ms": float(p["as is"][0]), "as_is_p99_ms": float(p["as is"][1]),
                                  "flushed_p50_ms": float(p["flushed"][0]), "flushed_p99_ms": float(p["flushed"][1]),
                                  "as_is_over_flushed_p50_x": float(p["as is"][0] / p["flushed"][0]),
                                  "max_abs_diff_units": diff}
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
