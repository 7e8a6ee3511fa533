"""One ONNX Runtime session per model file, configured for a control loop.

One intra-op thread and sequential execution: a single thread leaves the other core to video decoding
and the tick. ONNX Runtime releases the GIL while it computes, so a worker thread running `run` keeps
the loop responsive.

Every session in the project is made here (`session`), with ORT_ENABLE_ALL, whose NCHWc layout
transformer rewrites the convolutions into blocked-layout kernels plus reorders. Whether that pays
depends on the CPU (bench/inference.py compares the settings; BENCHMARKS.md has the figures): fp32 M1,
at batch 1 and at offline evaluation's batch 256, ran slower with it on an Intel Xeon with AVX-512, and
faster on an AMD EPYC with AVX2 and on one with AVX-512; int8 barely changed either way. So it is
switched off on Intel CPUs with AVX-512 only (`nchwc_pays`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort


class ModelError(Exception):
    """A model that cannot be loaded or run as declared; the message names the file."""


_DTYPES = {"tensor(uint8)": np.uint8, "tensor(float)": np.float32, "tensor(double)": np.float64}


def _cpuinfo(key: str) -> str:
    """The first value of `key` in /proc/cpuinfo ("" where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.split(":", 1)[0].strip() == key), "")
    except OSError:
        return ""


def cpu_flags() -> frozenset[str]:
    """This CPU's feature flags (empty where /proc/cpuinfo has none)."""
    return frozenset(_cpuinfo("flags").split())


def cpu_vendor() -> str:
    """"GenuineIntel", "AuthenticAMD", ... ("" where unknown)."""
    return _cpuinfo("vendor_id")


def nchwc_pays(vendor: str, flags: frozenset[str]) -> bool:
    """Whether ORT's NCHWc layout makes the policies faster on this CPU (measured: module docstring)."""
    return not (vendor == "GenuineIntel" and "avx512f" in flags)


DISABLED_OPTIMIZERS = () if nchwc_pays(cpu_vendor(), cpu_flags()) else ("NchwcTransformer",)


def session_options(threads: int = 1) -> ort.SessionOptions:
    """The project's session options (a benchmark may add to them, e.g. profiling)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3
    return options


def session(path: str | Path | bytes, *, threads: int = 1, options: ort.SessionOptions | None = None) -> ort.InferenceSession:
    """An ONNX Runtime CPU session with the project's settings (`options`: session_options(threads) or
    a benchmark's addition to them) for a model file (or a serialized model); raises what onnxruntime raises."""
    return ort.InferenceSession(path if isinstance(path, bytes) else str(path), options or session_options(threads), providers=["CPUExecutionProvider"],
                                disabled_optimizers=list(DISABLED_OPTIMIZERS))


class OnnxModel:
    def __init__(self, path: str | Path, *, threads: int = 1):
        self.path = Path(path)
        # Shared by every run, so that cancel() from another thread stops the one in progress.
        self._run_options = ort.RunOptions()
        self._run_options.log_severity_level = 4  # a cancelled run is reported by us, in one line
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
            values = self.session.run(self.outputs, cast, self._run_options)
        except Exception as exc:
            raise ModelError(f"{self.path}: inference failed: {exc}") from None
        return dict(zip(self.outputs, values))

    def cancel(self) -> None:
        """Stop the run in progress (from any thread; ONNX Runtime checks between nodes and Loop
        iterations) and every later one: for a model that is being given up."""
        self._run_options.terminate = True
