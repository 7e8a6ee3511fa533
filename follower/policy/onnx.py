"""One ONNX Runtime session per model file, configured for a control loop.

One intra-op thread and sequential execution: a single thread leaves the other core to video decoding
and the tick. ONNX Runtime releases the GIL while it computes, so a worker thread running `run` keeps
the loop responsive.

Every session in the project is made here (`session`), with ORT's NCHWc layout transformer switched off:
it rewrites our ResNet-8's convolutions into blocked-layout kernels plus reorders that are much slower
on these small feature maps (block3's 256-channel 4x7 convolutions most): M1 runs 1.6x faster without it
at batch 1 and 1.2-1.6x at offline evaluation's batch 256 (bench/inference.py, BENCHMARKS.md). The rest
of ORT_ENABLE_ALL stays on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort


class ModelError(Exception):
    """A model that cannot be loaded or run as declared; the message names the file."""


_DTYPES = {"tensor(uint8)": np.uint8, "tensor(float)": np.float32, "tensor(double)": np.float64}


DISABLED_OPTIMIZERS = ("NchwcTransformer",)


def session(path: str | Path, *, threads: int = 1) -> ort.InferenceSession:
    """An ONNX Runtime CPU session with the project's settings (raises what onnxruntime raises)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"],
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
