"""One ONNX Runtime session per model file, configured for a control loop.

One intra-op thread and sequential execution: a single thread leaves the other core to video decoding
and the tick. ONNX Runtime releases the GIL while it computes, so a worker thread running `run` keeps
the loop responsive.

Every session in the project is made here (`session`), with ORT_ENABLE_ALL, whose NCHWc layout
transformer rewrites the convolutions into blocked-layout kernels plus reorders. Whether that pays
depends on the CPU (bench/inference.py, BENCHMARKS.md): with AVX-512 (16-float blocks; an Intel Xeon)
fp32 M1 ran 1.54x faster without it, at batch 1 and at offline evaluation's batch 256, and int8 the
same either way; with AVX2 (8-float blocks; an AMD EPYC) it ran 1.31x faster with it (1.38x at batch
256), int8 1.04-1.07x. So it is switched off where the CPU has AVX-512 only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort


class ModelError(Exception):
    """A model that cannot be loaded or run as declared; the message names the file."""


_DTYPES = {"tensor(uint8)": np.uint8, "tensor(float)": np.float32, "tensor(double)": np.float64}


def cpu_flags() -> frozenset[str]:
    """This CPU's feature flags (/proc/cpuinfo; empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            return frozenset(next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), []))
    except OSError:
        return frozenset()


DISABLED_OPTIMIZERS = ("NchwcTransformer",) if "avx512f" in cpu_flags() else ()


def session_options(threads: int = 1) -> ort.SessionOptions:
    """The project's session options (a benchmark may add to them, e.g. profiling)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3
    return options


def session(path: str | Path, *, threads: int = 1, options: ort.SessionOptions | None = None) -> ort.InferenceSession:
    """An ONNX Runtime CPU session with the project's settings (`options`: session_options(threads) or
    a benchmark's addition to them); raises what onnxruntime raises."""
    return ort.InferenceSession(str(path), options or session_options(threads), providers=["CPUExecutionProvider"],
                                disabled_optimizers=list(DISABLED_OPTIMIZERS))


class OnnxModel:
    def __init__(self, path: str | Path, *, threads: int = 1):
        self.path = Path(path)
        try:
            self.session = session(self.path, threads=threads)
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ModelError(f"{self.path}: cannot load ONNX model: {exc}") from None
        self.inputs = {i.name: (tuple(i.shape), _DTYPES.get(i.type)) for i in self.session.get_inputs()}
        self.outputs = [o.name for o in self.session.get_outputs()]

    def run(self, **feeds: np.ndarray) -> dict[str, np.ndarray]:
        """Run on named inputs (cast to the model's dtypes); returns every output by name."""
        if set(feeds) != set(self.inputs):
            raise ModelError(f"{self.path}: inputs {sorted(feeds)} given, model takes {sorted(self.inputs)}")
        cast = {name: np.ascontiguousarray(feeds[name], dtype=self.inputs[name][1]) for name in self.inputs}
        try:
            values = self.session.run(self.outputs, cast)
        except Exception as exc:
            raise ModelError(f"{self.path}: inference failed: {exc}") from None
        return dict(zip(self.outputs, values))
