"""Where an ONNX model's time goes: ONNX Runtime's own profile, per node, at batch 1 on one thread.

    .venv/bin/python -m bench.nodes policies/a1-int8/m1.onnx [policies/a1/m1.onnx ...] [--runs 300] [--top 12]

Runs each model `--runs` times in the project's session (follower.policy.onnx.session) with ORT's profiler
on, and prints the sum of the nodes' median kernel times and the `--top` nodes by median, with the
operator each became after ORT's graph optimizations (a QDQ group runs as one QLinearConv, for instance).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort

from follower.policy.onnx import session as project_session
from follower.policy.onnx import session_options


def profile(path: Path, runs: int) -> dict[tuple[str, str], list[float]]:
    options = session_options(threads=1)
    options.enable_profiling = True
    options.profile_file_prefix = str(Path(tempfile.gettempdir()) / f"follower-nodes-{os.getpid()}")
    session = project_session(path, options=options)
    rng = np.random.default_rng(0)
    feeds = {}
    for i in session.get_inputs():
        shape = [1 if isinstance(d, str) or d is None else d for d in i.shape]
        feeds[i.name] = (rng.integers(0, 256, shape).astype(np.uint8) if i.type == "tensor(uint8)"
                         else rng.normal(0, 0.3, shape).astype(np.float32))
    for _ in range(runs):
        session.run(None, feeds)
    trace = Path(session.end_profiling())
    try:
        events = json.loads(trace.read_text())
    finally:
        trace.unlink()
    times = collections.defaultdict(list)
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            times[(e["args"].get("op_name", "?"), e["name"][: -len("_kernel_time")])].append(e["dur"] / 1000.0)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+", type=Path)
    parser.add_argument("--runs", type=int, default=300)
    parser.add_argument("--top", type=int, default=12)
    args = parser.parse_args()
    print(f"onnxruntime {ort.__version__}, 1 thread, load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for path in args.models:
        times = profile(path, args.runs)
        medians = {k: float(np.median(v)) for k, v in times.items()}
        print(f"\n{path}: {len(medians)} nodes, sum of their median kernel times {sum(medians.values()):.3f} ms")
        print("| median | operator | node |\n| --- | --- | --- |")
        for (op, name), ms in sorted(medians.items(), key=lambda kv: -kv[1])[: args.top]:
            print(f"| {ms * 1000:.0f} us | {op} | {name} |")


if __name__ == "__main__":
    main()
