"""An fp32 policy folder -> an int8 one: static quantization of its CNNs with ONNX Runtime.

    follower quantize policies/a1 --calibration data/synth-60.h5 --out runs/a1-int8

M1 and M2 are quantized statically in QDQ format: int8 weights per output channel (symmetric), uint8
activations per tensor, their ranges measured on frames of the calibration file's training sessions (its
test sessions are never read: calibrating on test frames would flatter the test R²), by MinMax or the
99.9th percentile, whichever stays closer to fp32 on other training frames (`--method auto`); three
layers stay float (`float_layers`: the last dense layer and the last residual sum's two convolutions),
which keeps every R² on the unseen users within 0.01 of fp32 (BENCHMARKS.md section 2). M3 (an
MLP of 35k parameters, a few microseconds) stays fp32. The new folder is a normal policy: the same approach, inputs
and controller, a manifest whose int8 models say `precision = "int8"` and whose [quantization] names the
fp32 source and the calibration frames, and no [metrics] (they were the fp32 model's; measure the int8
ones with `follower experiments r2`). Written beside `out`, then renamed into place, as export does.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import io
import shutil
import tempfile
from pathlib import Path

import numpy as np

from follower.core.types import wrap_angle
from follower.dataset import Dataset
from follower.files import sha256_file
from follower.learn.train import INPUTS, TARGET
from follower.policy.base import PolicyError
from follower.policy.manifest import Calibration, Quantization, load_manifest, parse_manifest, write_manifest
from follower.policy.onnx import session

QUANTIZED_ROLES = ("m1", "m2")  # the CNNs; M3 stays fp32
METHODS = ("auto", "minmax", "percentile", "entropy")
# auto: quantize with each and keep the one closest to fp32 on held-out training frames. Which wins
# depends on the model and the frames; on the shipped policies the percentile, by little for M1 and by
# far for M2 (BENCHMARKS.md).
AUTO = ("minmax", "percentile")
PERCENTILE = 99.9
CHECK_FRAMES = 256  # held-out training frames (not calibration ones) that compare int8 with fp32
BATCH = 32


class QuantizeError(Exception):
    """A quantization that cannot be done; the message says why."""


def calibration_frames(data: str | Path, frames: int, *, seed: int = 0) -> dict:
    """`frames` frames (image, odom) spread evenly over the training sessions of `data`, shuffled, and
    the number of those sessions (sessions)."""
    with Dataset(data) as ds:
        test = set(ds.test_sessions())
        train = [s for s in ds.sessions if s not in test]
        if not train:
            raise QuantizeError(f"{data}: every session is a test session; calibrate on training frames")
        per = max(1, -(-frames // len(train)))
        images, odom = [], []
        for s in train:
            n = ds.session_length(s)
            index = np.unique(np.linspace(0, n - 1, min(per, n)).astype(int))
            images.append(ds.read(s, "image", index))
            odom.append(ds.read(s, "odom", index).astype(np.float32))
    order = np.random.default_rng(seed).permutation(sum(len(i) for i in images))[:frames]
    return {"image": np.concatenate(images)[order], "odom": np.concatenate(odom)[order], "sessions": len(train)}


class _Reader:
    """onnxruntime.quantization's CalibrationDataReader over in-memory frames, in batches."""

    def __init__(self, arrays: dict[str, np.ndarray], names: tuple[str, ...]):
        n = len(arrays["image"])
        self._batches = iter([{k: arrays[k][i : i + BATCH] for k in names} for i in range(0, n, BATCH)])

    def get_next(self):
        return next(self._batches, None)


def float_layers(path: Path) -> list[str]:
    """The layers that stay float, where one uint8 scale per tensor costs the most:

    - the last dense layer (and a view head's): one scale over its four outputs gives the one with the smallest spread (z,
      or the climb rate) a step set by the largest (theta over 2 pi, the range); quantized, it cost vz
      about 0.2 of R² on the unseen users (0.86 -> 0.66 for A1, 0.84 -> 0.66 for A2). 128 x 4
      multiply-adds.
    - the convolutions whose sum is the backbone's last feature map (the last residual block's second
      convolution and its shortcut, the inputs of the last Add): kept float one at a time, these two
      were the only layers that moved the int8 - fp32 difference much (M2: vz from 0.31 to 0.20 and
      0.15 of its spread); together they bring it to 0.07, and every variable's R² on the unseen
      users to within 0.01 of fp32 (BENCHMARKS.md section 2).
    """
    import onnx

    graph = onnx.load(str(path)).graph
    producer = {out: n for n in graph.node for out in n.output}
    sums = [[producer[i].name for i in n.input if i in producer and producer[i].op_type == "Conv"]
            for n in graph.node if n.op_type == "Add"]  # graph order is topological
    last_sum = next((convs for convs in reversed(sums) if convs), [])
    # The last dense layers: those no ReLU follows (the pose's, and a view head's, follower.learn.view).
    relu_inputs = {i for n in graph.node if n.op_type == "Relu" for i in n.input}
    last_dense = [n.name for n in graph.node if n.op_type == "Gemm" and n.output[0] not in relu_inputs]
    return last_dense + last_sum


def quantize_model(src: Path, dst: Path, kind: str, arrays: dict[str, np.ndarray], method: str) -> None:
    """Static QDQ quantization of one model; activation ranges by `method` over `arrays`."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quant_pre_process, quantize_static

    # The histogram calibrators print their progress; the command prints its own lines.
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)  # shapes and fusions, as ORT advises
        quantize_static(
            str(pre), str(dst), _Reader(arrays, INPUTS[kind]), quant_format=QuantFormat.QDQ, per_channel=True,
            nodes_to_exclude=float_layers(pre),
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
            calibrate_method={"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
                              "entropy": CalibrationMethod.Entropy}[method],
            # Convolutions and dense layers only: the pre-activation BatchNorms have no int8 kernel and
            # stay float between a DequantizeLinear and the next QuantizeLinear.
            op_types_to_quantize=["Conv", "Gemm"],
            extra_options={"WeightSymmetric": True, "ActivationSymmetric": False, "CalibPercentile": PERCENTILE},
        )


def disagreement(fp32: Path, int8: Path, kind: str, arrays: dict[str, np.ndarray]) -> tuple[float, float]:
    """(RMS of int8 - fp32 over fp32's spread, averaged over the outputs; largest |int8 - fp32|) on
    `arrays`, both run as the runtime runs them."""
    feeds = {k: arrays[k] for k in INPUTS[kind]}
    a, b = (session(p).run([TARGET[kind]], feeds)[0].astype(np.float64) for p in (fp32, int8))
    return output_disagreement(kind, a, b)


def output_disagreement(kind: str, a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """disagreement() of outputs `b` against `a`. M1's theta differences are wrapped to [-pi, pi): a head
    seen from behind is the same answer at +3.1 and -3.1."""
    d = b - a
    if kind == "m1":
        d[:, 3] = wrap_angle(d[:, 3])
    spread = np.maximum(a.std(axis=0), 1e-9)
    return float(np.mean(np.sqrt((d ** 2).mean(axis=0)) / spread)), float(np.max(np.abs(d)))


def quantize_policy(src: str | Path, out: str | Path, *, calibration: str | Path, frames: int = 1024,
                    method: str = "auto", name: str | None = None, echo=print):
    """Write the int8 version of the fp32 policy folder `src` to `out`; returns its manifest read back."""
    src, out, calibration = Path(src), Path(out), Path(calibration)
    if method not in METHODS:
        raise QuantizeError(f"calibration method must be one of {list(METHODS)}, got {method!r}")
    try:
        manifest = load_manifest(src)
    except PolicyError as exc:
        raise QuantizeError(str(exc)) from None
    if manifest.quantization is not None:
        raise QuantizeError(f"{src} is already int8 (quantized from {manifest.quantization.source})")
    roles = [r for r in manifest.models if r in QUANTIZED_ROLES]
    if not roles:
        raise QuantizeError(f"{src}: no CNN (m1 or m2) to quantize in approach {manifest.approach}")
    if len(roles) > 1:  # the manifest records one calibration; the built-in approaches have one CNN
        raise QuantizeError(f"{src}: {roles}: one CNN per policy can be quantized")
    if out.resolve() == src.resolve():
        raise QuantizeError(f"--out {out} is the fp32 policy itself; write the int8 policy to another folder")
    drawn = calibration_frames(calibration, frames + CHECK_FRAMES)
    sessions = drawn.pop("sessions")
    total = len(drawn["image"])
    cut = min(frames, total)
    cut = cut // BATCH * BATCH or cut  # whole batches: the histogram calibrators need equal ones
    arrays = {k: v[:cut] for k, v in drawn.items()}
    check = {k: v[cut:] for k, v in drawn.items()} if total > cut else arrays  # a tiny file: no frames left over
    which = "held-out training" if total > cut else "calibration"

    from follower.learn.export import publish, staging

    with staging(out) as tmp:
        entries = {}
        for role, entry in manifest.models.items():
            path = tmp / entry.file
            if role in roles:
                tried = {}
                for m in AUTO if method == "auto" else (method,):
                    quantize_model(src / entry.file, tmp / f"{role}.{m}.onnx", role, arrays, m)
                    tried[m] = disagreement(src / entry.file, tmp / f"{role}.{m}.onnx", role, check)
                    echo(f"{role} ({m}): int8 vs fp32 on {len(check['image'])} {which} frames: RMS difference "
                         f"{tried[m][0]:.3f} of the outputs' spread, max |diff| = {tried[m][1]:.3g}")
                chosen = min(tried, key=lambda m: tried[m][0])
                (tmp / f"{role}.{chosen}.onnx").rename(path)
                for m in tried:
                    (tmp / f"{role}.{m}.onnx").unlink(missing_ok=True)
                entries[role] = entry.model_copy(update={"sha256": sha256_file(path), "precision": "int8"})
            else:
                shutil.copyfile(src / entry.file, path)
                entries[role] = entry
        now = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
        quant = Quantization(
            source=str(src), source_sha256={r: manifest.models[r].sha256 for r in roles}, date=now,
            calibration=Calibration(dataset=str(calibration), dataset_sha256=sha256_file(calibration),
                                    frames=len(arrays["image"]), sessions=sessions, method=chosen,
                                    percentile=PERCENTILE if chosen == "percentile" else None,
                                    check_frames=len(check["image"]), rms_difference=round(tried[chosen][0], 4)),
        )
        # Validated afresh (a model_copy would skip the checks, and keep the source's folder).
        int8 = parse_manifest({
            **manifest.model_dump(mode="json", exclude_none=True), "name": name or out.name,
            "description": f"{manifest.description} (int8)", "models": {r: e.model_dump(mode="json", exclude_none=True) for r, e in entries.items()},
            "metrics": None, "quantization": quant.model_dump(mode="json")}, str(tmp / "policy.toml"))
        write_manifest(int8, tmp)
        publish(int8, tmp, out)
    return load_manifest(out)
