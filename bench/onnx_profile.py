"""Where a model's time goes: ONNX Runtime's own profiler, per node, at batch 1 on one thread.

Runs each model file with the session options the daemon uses (follower.policy.onnx), on a random
uint8 frame, and prints its kernel time per run (mean over the runs) with the nodes that take the
most, float and int8 nodes told apart by their op (QLinearConv, QGemm: int8; Conv, Gemm: float).

    .venv/bin/python -m bench.onnx_profile policies/a1-int8/m1.onnx policies/a1/m1.onnx --runs 300
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import tempfile
from pathlib import Path

import numpy as np

INT8_OPS = {"QLinearConv", "QGemm", "QLinearMatMul", "ConvInteger", "MatMulInteger"}
FLOAT_HEAVY_OPS = {"Conv", "FusedConv", "Gemm", "FusedGemm", "MatMul"}


def profile(path: Path, runs: int, top: int) -> None:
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
                             else rng.normal(size=shape).astype(np.float32))
        for _ in range(20):  # warm-up, not profiled apart: the mean over many runs hides it
            sess.run(None, feeds)
        for _ in range(runs):
            sess.run(None, feeds)
        events = json.loads(Path(sess.end_profiling()).read_text())
    per_node: collections.Counter = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            per_node[(e["args"].get("op_name", "?"), e["name"][: -len("_kernel_time")])] += e["dur"]
    total = sum(per_node.values())
    calls = runs + 20
    by_kind = collections.Counter()
    for (op, _), us in per_node.items():
        by_kind["int8" if op in INT8_OPS else "float conv/dense" if op in FLOAT_HEAVY_OPS else "other"] += us
    print(f"{path}: {total / calls / 1000:.3f} ms of kernels per run ({calls} runs); "
          + ", ".join(f"{k} {100 * v / total:.0f} %" for k, v in by_kind.most_common()))
    for (op, name), us in per_node.most_common(top):
        print(f"  {us / calls:8.1f} us  {100 * us / total:5.1f} %  {op:16s} {name}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+", type=Path)
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--top", type=int, default=8)
    args = ap.parse_args()
    for path in args.models:
        profile(path, args.runs, args.top)


if __name__ == "__main__":
    main()
