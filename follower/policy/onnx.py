"""One ONNX Runtime session per model file, configured for a control loop.

One intra-op thread and sequential execution: a batch-1 ResNet-8 runs in about 1 ms that way, and a
single thread leaves the other core to video decoding and the tick (shared/notes/MEASURED.md). ONNX
Runtime releases the GIL while it computes, so a worker thread running `run` keeps the loop responsive.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort


class ModelError(Exception):
    """A model that cannot be loaded or run as declared; the message names the file."""


_DTYPES = {"tensor(uint8)": np.uint8, "tensor(float)": np.float32, "tensor(double)": np.float64}


class OnnxModel:
    def __init__(self, path: str | Path, *, threads: int = 1):
        self.path = Path(path)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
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
