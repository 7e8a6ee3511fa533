"""Where an ONNX model's time goes: ONNX Runtime's own profiler, per node, at batch 1 on one thread.

    python -m bench onnx_profile policies/a1-int8/m1.onnx policies/a1/m1.onnx [--runs 300] [--top 8] [--json PATH]

Runs each model file in the daemon's session (follower.policy.onnx.session and its options), on a random
uint8 frame, after 20 warm-up runs, and prints its kernel time per run (the mean over the runs), the sum
of the nodes' median kernel times, the shares of int8 nodes, float convolutions and dense layers and the
rest (told apart by their op after ORT's graph optimizations: QLinearConv, QGemm: int8; Conv, Gemm:
float; a QDQ group runs as one QLinearConv), and the `--top` nodes by time.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench import onnx_file, positive, standalone

INT8_OPS = {"QLinearConv", "QGemm", "QLinearMatMul", "ConvInteger", "MatMulInteger"}
FLOAT_HEAVY_OPS = {"Conv", "FusedConv", "Gemm", "FusedGemm", "MatMul"}
WARM_UP = 20


def node_times(path: Path, runs: int) -> dict[tuple[str, str], list[float]]:
    """(op, node) -> its kernel time in microseconds, one entry per profiled run."""
    from follower.policy.onnx import session, session_options

    with tempfile.TemporaryDirectory() as tmp:
        options = session_options()
        options.enable_profiling = True
        options.profile_file_prefix = os.path.join(tmp, "profile")
        sess = session(path, options=options)
        rng = np.random.default_rng(0)
        feeds = {}
        for i in sess.get_inputs():
            shape = [1 if not isinstance(d, int) else d for d in i.shape]
            feeds[i.name] = (rng.integers(0, 256, shape, dtype=np.uint8) if i.type == "tensor(uint8)"
                             else rng.normal(0, 0.3, shape).astype(np.float32))
        for _ in range(WARM_UP + runs):
            sess.run(None, feeds)
        events = json.loads(Path(sess.end_profiling()).read_text())
    times = collections.defaultdict(list)
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            times[(e["args"].get("op_name", "?"), e["name"][: -len("_kernel_time")])].append(float(e["dur"]))
    return {k: v[WARM_UP:] for k, v in times.items()}  # the first runs allocate: left out


def profile(path: Path, runs: int, top: int) -> dict:
    times = node_times(path, runs)
    total = {k: sum(v) for k, v in times.items()}
    everything = sum(total.values())
    by_kind: collections.Counter = collections.Counter()
    for (op, _), us in total.items():
        by_kind["int8" if op in INT8_OPS else "float conv/dense" if op in FLOAT_HEAVY_OPS else "other"] += us
    medians = {k: float(np.median(v)) for k, v in times.items()}
    figures = {"kernels_per_run_ms": everything / runs / 1000, "sum_of_node_medians_ms": sum(medians.values()) / 1000,
               "nodes_count": len(times), "share_pct": {k: 100 * v / everything for k, v in by_kind.most_common()},
               "top_nodes": []}
    print(f"{path}: {figures['kernels_per_run_ms']:.3f} ms of kernels per run ({runs} runs; sum of the {len(times)} "
          f"nodes' medians {figures['sum_of_node_medians_ms']:.3f} ms); "
          + ", ".join(f"{k} {v:.0f} %" for k, v in figures["share_pct"].items()))
    for (op, name), us in sorted(total.items(), key=lambda kv: -kv[1])[:top]:
        print(f"  {us / runs:8.1f} us  {100 * us / everything:5.1f} %  {op:16s} {name}")
        figures["top_nodes"].append({"node": name, "op": op, "mean_us": us / runs, "median_us": medians[(op, name)],
                                     "share_pct": 100 * us / everything})
    return figures


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+", type=onnx_file)
    ap.add_argument("--runs", type=positive(int), default=300)
    ap.add_argument("--top", type=positive(int), default=8)
    args = ap.parse_args(argv)
    import onnxruntime as ort

    print(f"onnxruntime {ort.__version__}, 1 thread, load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return {str(path): profile(path, args.runs, args.top) for path in args.models}


if __name__ == "__main__":
    sys.exit(standalone(__file__))
