"""`policy.toml`: what a policy folder holds, and the check that its ONNX files are what it says.

A policy folder (policies/<name>/) holds one ONNX file per model role, this manifest and a model card.
Example (A1; the others have no [controller], A3 has [models.m1] and [models.m3]):

    name = "a1"
    approach = "A1"
    description = "M1 pose estimator + controller C"
    mirror_average = false          # optional: M1 (A1, A3) or M2 (A2) also on the mirrored frame, answers averaged

    [input]
    width = 108
    height = 60
    color = "rgb"
    resize = "area"
    layout = "NHWC"
    dtype = "uint8"
    scaling = "image: uint8 RGB NHWC, converted inside the graph to float32 NCHW and divided by 255 ..."

    [models.m1]
    file = "m1.onnx"
    sha256 = "3f5c..."
    parameters = 1334404

    [models.m1.inputs.image]
    shape = ["N", 60, 108, 3]
    dtype = "uint8"

    [models.m1.outputs.pose]
    shape = ["N", 4]
    dtype = "float32"
    fields = ["x", "y", "z", "theta"]

    [controller]                    # A1 only: follower.core.controller.ControllerParams
    distance = 1.5
    ...

    [provenance]
    dataset = "data/synth.h5"
    dataset_sha256 = "..."
    commit = "..."                  # at export
    date = "2026-12-13T03:00:00+00:00"

    [provenance.training.m1]        # one table per trained model
    seed = 0
    train_size = 50000
    epochs = 41
    ...

    [metrics]                       # optional: test-set R² (and RMSE) per control variable
    split = "test"
    frames = 11035
    r2 = { ax = 0.6, ay = 0.55, vz = 0.8, wz = 0.9 }

    [quantization]                  # int8 policies only (models.<role>.precision = "int8")
    source = "policies/a1"          # the fp32 policy it was made from, and its files' sha256
    source_sha256 = { m1 = "b4b9..." }
    calibration = { dataset = "data/synth-60.h5", dataset_sha256 = "...", frames = 1024, sessions = 60,
                    method = "percentile", percentile = 99.9, check_frames = 256, rms_difference = 0.18 }

    [view]                          # M1 with a second output `view` only (follower.learn.view, follower.core.view)
    turn_rate = 1.7557              # and the sighting, ax_scale, features, the fit's data and held-out figures
    ...

Shape entries are integers or a name for a dynamic dimension ("N", the batch). `load_manifest(folder)`
validates the file (unknown keys are refused), the roles the approach needs (A1 {m1}, A2 {m2},
A3 {m1, m3}), the role contracts (input and output names, shapes, dtypes the runtime feeds), and every
ONNX file: inside the folder (no absolute path, no "..", no symbolic link out of it; checked before
anything is read), present, sha256 equal, its graph's inputs and outputs equal to what the manifest declares
(read with ONNX Runtime), and its precision (int8 exactly when the graph holds quantization operators).
Any mismatch raises PolicyError naming the file and the mismatch.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path, PurePosixPath
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator

from follower.core.controller import ControllerParams
from follower.core.types import CONTROL_FIELDS, IMAGE_SHAPE, POSE_FIELDS
from follower.core.view import VIEW_FIELDS
from follower.policy.base import PolicyError
from follower.files import sha256_file, write_text_atomic
from follower.tomlfile import read_toml

MANIFEST = "policy.toml"

# The models each built-in approach needs (a plugin approach declares its own roles).
ROLES: dict[str, tuple[str, ...]] = {"A1": ("m1",), "A2": ("m2",), "A3": ("m1", "m3")}

_IMAGE = (("N", *IMAGE_SHAPE), "uint8")
# Role contracts: what the runtime feeds (name -> (shape, dtype)) and reads (name -> (shape, dtype, fields)),
# and the outputs a model of the role may have besides (an M1's view head, follower.learn.view).
ROLE_IO: dict[str, dict] = {
    "m1": {"inputs": {"image": _IMAGE}, "outputs": {"pose": (("N", 4), "float32", POSE_FIELDS)},
           "optional_outputs": {"view": (("N", 3), "float32", VIEW_FIELDS)}},
    "m2": {
        "inputs": {"image": _IMAGE, "odom": (("N", 2), "float32")},
        "outputs": {"control": (("N", 4), "float32", CONTROL_FIELDS)},
    },
    "m3": {
        "inputs": {"pose": (("N", 4), "float32"), "odom": (("N", 2), "float32")},
        "outputs": {"control": (("N", 4), "float32", CONTROL_FIELDS)},
    },
}

_ORT_TYPES = {"tensor(uint8)": "uint8", "tensor(float)": "float32", "tensor(double)": "float64",
              "tensor(int64)": "int64", "tensor(float16)": "float16"}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Dim = int | str


class TensorSpec(_Model):
    shape: list[Dim] = Field(min_length=1)
    dtype: Literal["uint8", "float32", "float64", "int64", "float16"]
    fields: list[str] | None = None  # names of the last axis' entries (outputs)


class InputSpec(_Model):
    """The image a policy expects, as the daemon must prepare it (follower.video.preprocess)."""

    width: int = Field(IMAGE_SHAPE[1], gt=0)
    height: int = Field(IMAGE_SHAPE[0], gt=0)
    color: Literal["rgb", "bgr"] = "rgb"
    resize: Literal["area", "linear"] = "area"
    layout: Literal["NHWC", "NCHW"] = "NHWC"
    dtype: Literal["uint8", "float32"] = "uint8"
    scaling: str = Field(min_length=1, description="what the graph does to its raw inputs, in words")


INSIDE = "must name a file inside the policy folder"


class ModelEntry(_Model):
    file: str = Field(min_length=1)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    parameters: int | None = Field(None, ge=0)
    # int8: a statically quantized (QDQ) graph, described by the manifest's [quantization]
    precision: Literal["fp32", "int8"] = "fp32"
    inputs: dict[str, TensorSpec] = Field(min_length=1)
    outputs: dict[str, TensorSpec] = Field(min_length=1)

    @field_validator("file")
    @classmethod
    def _relative_and_inside(cls, file: str) -> str:
        # Checked before anything is opened: a manifest must not make us read (or print the digest of)
        # another policy's model, or /etc/shadow. Symbolic links are checked on load (Manifest.path).
        parts = PurePosixPath(file).parts
        if file.startswith(("/", "\\")) or "\\" in file or ".." in parts or "\0" in file:
            raise ValueError(INSIDE)
        return file


class TrainingProvenance(_Model):
    """How one model was trained (follower.learn.train's run.json)."""

    seed: int
    train_size: int = Field(ge=0)
    epochs: int = Field(ge=0)
    training_seconds: float = Field(ge=0)
    commit: str
    date: str
    best_epoch: int | None = None
    best_val_loss: float | None = None
    val_size: int | None = None
    val_mode: str | None = None
    augment: str | None = None
    pose_head: str | None = None  # M1's output encoding while training (follower.learn.models.POSE_HEADS)
    control_loss: float | None = None  # M1: weight of controller C's error in its loss (0 or None: pose only)
    control_error: str | None = None  # that error (follower.learn.control_loss.ERRORS)
    init: str | None = None  # the run (or policy folder) whose weights training started from
    init_sha256: str | None = None  # that policy's model file, which a later export may replace
    lr: float | None = None  # Adam's initial learning rate
    pose_from: str | None = None  # M3: the policy whose M1 estimates were its pose input (else true poses)
    pose_from_sha256: str | None = None  # that M1's ONNX file
    stop_reason: str | None = None
    precision: str | None = None
    dataset: str | None = None  # several files: their paths joined by " + "
    dataset_sha256: str | None = None  # several files: the sha256 of theirs (follower.learn.train.data_digests)
    dataset_files: dict[str, str] | None = None  # each file trained on -> its sha256


class Provenance(_Model):
    dataset: str
    dataset_sha256: str
    commit: str  # of the export
    date: str  # of the export
    training: dict[str, TrainingProvenance] = Field(default_factory=dict)


class Metrics(_Model):
    split: str = "test"
    frames: int | None = Field(None, ge=0)
    r2: dict[str, float] = Field(default_factory=dict)  # per control variable (ax, ay, vz, wz)
    rmse: dict[str, float] = Field(default_factory=dict)
    pose_r2: dict[str, float] = Field(default_factory=dict)  # M1's pose estimate, where there is one
    baseline_r2: dict[str, float] = Field(default_factory=dict)  # the mean predictor (train-set mean)
    # The spread over the evaluated sessions (one user each): median and worst R² per variable.
    users: int | None = Field(None, ge=0)
    r2_median: dict[str, float] = Field(default_factory=dict)
    r2_worst: dict[str, float] = Field(default_factory=dict)
    pose_r2_worst: dict[str, float] = Field(default_factory=dict)
    data: str | None = None  # the file evaluated on


class Calibration(_Model):
    """The frames the int8 activation ranges were measured on: training frames, never test frames."""

    dataset: str
    dataset_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    frames: int = Field(gt=0)
    sessions: int = Field(gt=0)
    method: Literal["minmax", "percentile", "entropy"]
    percentile: float | None = Field(None, gt=0, le=100)  # method percentile: the range's percentile
    # int8 against fp32 on other training frames: RMS difference over fp32's spread, mean over outputs
    check_frames: int | None = Field(None, gt=0)
    rms_difference: float | None = Field(None, ge=0)


class Quantization(_Model):
    """How the int8 models of this folder were made from an fp32 policy (follower.learn.quantize)."""

    format: Literal["QDQ"] = "QDQ"
    weights: Literal["int8 per-channel"] = "int8 per-channel"
    activations: Literal["uint8 per-tensor"] = "uint8 per-tensor"
    source: str  # the fp32 policy folder
    source_sha256: dict[str, str]  # role -> sha256 of the fp32 ONNX file it was made from
    calibration: Calibration
    date: str


class ViewHead(_Model):
    """M1's view head (follower.learn.view): how it was fitted on M1's features, and how A1 uses it."""

    turn_rate: float = Field(gt=0, le=10)  # rad/s: A1's yaw rate towards a head out of view
    ax_scale: float = Field(1.0, ge=0, le=1)  # C's forward acceleration times this, there
    # A clear sighting, which sets the side a head out of view is on (follower.core.view.LastSeenSide):
    seen_confidence: float = Field(gt=0, le=1)  # in-view probability at least this
    seen_bearing_deg: float = Field(ge=0, lt=90)  # estimated |bearing| at least this
    bearing_limit_deg: float = Field(gt=0, lt=180)  # |bearing| beyond which a head is out of view
    features: Literal["pooled", "bands"] = "pooled"  # what of M1's it reads (follower.learn.view.add_features)
    hidden: int = Field(ge=0)  # hidden units (0: multinomial logistic regression)
    source_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")  # the M1 file it was added to
    dataset: str  # several files: their paths joined by " + " (the first one's users held out)
    dataset_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")  # several: follower.learn.train.data_digests
    train_users: int = Field(gt=0)
    train_frames: int = Field(gt=0)  # frames sampled (each also mirrored)
    val_users: int = Field(ge=0)
    val_frames: int = Field(ge=0)
    # On the validation users, with A1's mirror averaging where the policy has it:
    val_out_of_view: float | None = None  # fraction of frames with the head out of view
    val_accuracy: float | None = None  # most probable class right
    val_side_accuracy: float | None = None  # out-of-view frames whose side the view head alone gets right
    val_seen_side_accuracy: float | None = None  # ... whose side the last clear sighting gets right
    val_r2: dict[str, float] = Field(default_factory=dict)  # A1's R² with the view head
    val_r2_without: dict[str, float] = Field(default_factory=dict)  # and with C alone
    commit: str
    date: str


class RangeGuard(_Model):
    """The head distances M1 was trained on. A1 and A3 act on M1's range only within them: an estimate
    beyond is brought back to the nearest trained distance (follower.core.guard.clamp_range), so a user
    farther than any M1 has seen is approached at the farthest trained range, never extrapolated."""

    min_m: float = Field(gt=0, lt=20)
    max_m: float = Field(gt=0, lt=20)
    source: str = Field(min_length=1)  # what the range was measured on

    @model_validator(mode="after")
    def _ordered(self) -> "RangeGuard":
        if not self.min_m < self.max_m:
            raise ValueError(f"min_m must be below max_m, got {self.min_m} and {self.max_m}")
        return self


class Manifest(_Model):
    name: str = Field(min_length=1)
    approach: str = Field(min_length=1, description="A1, A2, A3 or a plugin's kind")
    description: str = ""
    input: InputSpec
    models: dict[str, ModelEntry] = Field(min_length=1)
    controller: ControllerParams | None = None
    provenance: Provenance | None = None
    metrics: Metrics | None = None
    quantization: Quantization | None = None
    view: ViewHead | None = None  # M1 has a `view` output, which A1 uses (follower.core.view)
    # M1 also runs on each frame mirrored left-right, and the two poses are averaged (follower.core.mirror):
    # one more M1 run a tick, for a pose that errs less on people it has not seen (not the paper's)
    mirror_average: bool = False
    range_guard: RangeGuard | None = None  # M1's trained distances (A1, A3)

    _folder: Path | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _roles(self) -> "Manifest":
        needed = ROLES.get(self.approach)
        if needed is not None:
            if set(self.models) != set(needed):
                raise ValueError(
                    f"approach {self.approach} needs models {list(needed)}, the manifest has {sorted(self.models)}"
                )
            if (self.approach == "A1") != (self.controller is not None):
                raise ValueError("[controller] is required for A1 and only for A1")
        m1 = self.models.get("m1")
        if (self.view is not None) != (m1 is not None and "view" in m1.outputs):
            raise ValueError("[view] describes an m1 output `view`: one needs the other")
        if self.range_guard is not None and m1 is None:
            raise ValueError("[range_guard] bounds M1's range: it needs an m1 model")
        int8 = sorted(r for r, e in self.models.items() if e.precision == "int8")
        if bool(int8) != (self.quantization is not None):
            raise ValueError(f"int8 models {int8} need [quantization], and [quantization] needs int8 models")
        if self.quantization is not None and set(self.quantization.source_sha256) != set(int8):
            raise ValueError(f"quantization.source_sha256 names {sorted(self.quantization.source_sha256)}, "
                             f"the int8 models are {int8}")
        return self

    @property
    def folder(self) -> Path | None:
        """The folder `load_manifest` read this manifest from."""
        return self._folder

    def path(self, role: str) -> Path:
        """The ONNX file of `role`, inside the manifest's folder (PolicyError where a symbolic link
        leads out of it)."""
        if self._folder is None:
            raise PolicyError(f"manifest {self.name!r} was not loaded from a folder")
        path = self._folder / self.models[role].file
        if not path.resolve().is_relative_to(self._folder.resolve()):
            raise PolicyError(f"{self._folder / MANIFEST}: models.{role}.file = {self.models[role].file!r}: "
                              f"{INSIDE} (it leads to {path.resolve()})")
        return path


# --- loading and checking ---------------------------------------------------------------------------


def _describe(error: dict) -> str:
    key = ".".join(str(p) for p in error["loc"])
    msg = error["msg"].removeprefix("Value error, ")
    if error["type"] == "extra_forbidden":
        return f"unknown key {key!r}"
    if error["type"] == "missing":
        return f"missing key {key!r}"
    if not key or isinstance(error.get("input"), dict):
        return msg
    return f"{key} = {error.get('input')!r}: {msg}"


def parse_manifest(data: dict, source: str = MANIFEST) -> Manifest:
    try:
        return Manifest.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise PolicyError(f"{source}: {_describe(errors[0])}{more}") from None


def _fmt_shape(shape) -> str:
    return "[" + ", ".join(str(d) for d in shape) + "]"


def _dims_match(declared: list, actual: list) -> bool:
    if len(declared) != len(actual):
        return False
    for d, a in zip(declared, actual):
        if isinstance(d, str):
            if isinstance(a, int):  # the graph fixes a dimension the manifest says is dynamic
                return False
        elif d != a:
            return False
    return True


def _check_contract(source: str, role: str, entry: ModelEntry, input_spec: InputSpec) -> None:
    """The manifest's declared IO against what the runtime feeds a built-in role."""
    contract = ROLE_IO.get(role)
    if contract is None:
        return
    for kind in ("inputs", "outputs"):
        declared = getattr(entry, kind)
        optional = contract.get(f"optional_{kind}", {})
        expected = {**contract[kind], **{k: v for k, v in optional.items() if k in declared}}
        if set(declared) != set(expected):
            may = f" (and may have {sorted(optional)})" if optional else ""
            raise PolicyError(f"{source}: models.{role}.{kind} are {sorted(declared)}, role {role} needs "
                              f"{sorted(contract[kind])}{may}")
        for name, want in expected.items():
            spec = declared[name]
            if not _dims_match(list(want[0]), spec.shape) or any(
                isinstance(w, str) != isinstance(s, str) for w, s in zip(want[0], spec.shape)
            ):
                raise PolicyError(f"{source}: models.{role}.{kind}.{name} has shape {_fmt_shape(spec.shape)}, "
                                  f"role {role} needs {_fmt_shape(want[0])}")
            if spec.dtype != want[1]:
                raise PolicyError(f"{source}: models.{role}.{kind}.{name} has dtype {spec.dtype}, role {role} needs {want[1]}")
            if kind == "outputs" and spec.fields is not None and tuple(spec.fields) != tuple(want[2]):
                raise PolicyError(f"{source}: models.{role}.outputs.{name}.fields = {spec.fields}, expected {list(want[2])}")
    if "image" in entry.inputs:
        shape = entry.inputs["image"].shape
        expected = ["N", input_spec.height, input_spec.width, 3] if input_spec.layout == "NHWC" else \
            ["N", 3, input_spec.height, input_spec.width]
        if not _dims_match(expected, shape) or input_spec.dtype != entry.inputs["image"].dtype:
            raise PolicyError(f"{source}: models.{role}.inputs.image {_fmt_shape(shape)} {entry.inputs['image'].dtype} "
                              f"disagrees with [input] ({input_spec.height}x{input_spec.width} "
                              f"{input_spec.layout} {input_spec.dtype})")


QUANTIZED_OPS = ("QuantizeLinear", "DequantizeLinear", "QLinearConv", "QLinearMatMul", "ConvInteger", "MatMulInteger")
# How a node's op_type is serialised (NodeProto field 4, length-delimited: tag 0x22, then the length).
# Read from the bytes because the `onnx` package is not a runtime dependency of the daemon.
_OP_TYPE_FIELDS = tuple(b"\x22" + bytes([len(op)]) + op.encode() for op in QUANTIZED_OPS)


def graph_precision(path: Path) -> str:
    """int8 if the graph holds quantization operators (QDQ or QOperator), else fp32."""
    data = Path(path).read_bytes()
    return "int8" if any(field in data for field in _OP_TYPE_FIELDS) else "fp32"


def check_onnx(path: Path, entry: ModelEntry, *, session=None) -> None:
    """The ONNX graph's inputs and outputs against the manifest entry (names, shapes, dtypes), and its
    precision (quantization operators present exactly when the entry says int8)."""
    if session is None:
        from follower.policy.onnx import session as make_session

        try:
            session = make_session(path)
        except Exception as exc:  # onnxruntime raises its own exception types
            raise PolicyError(f"{path}: not a loadable ONNX model: {exc}") from None
    for kind, values in (("inputs", session.get_inputs()), ("outputs", session.get_outputs())):
        declared = getattr(entry, kind)
        actual = {v.name: v for v in values}
        if list(actual) != list(declared) and set(actual) != set(declared):
            raise PolicyError(f"{path}: the graph's {kind} are {list(actual)}, the manifest declares {list(declared)}")
        for name, spec in declared.items():
            value = actual[name]
            shape = [d if isinstance(d, int) else (d or "?") for d in value.shape]
            if not _dims_match(spec.shape, shape):
                raise PolicyError(f"{path}: {kind[:-1]} {name!r} has shape {_fmt_shape(shape)} in the graph, "
                                  f"the manifest declares {_fmt_shape(spec.shape)}")
            dtype = _ORT_TYPES.get(value.type, value.type)
            if dtype != spec.dtype:
                raise PolicyError(f"{path}: {kind[:-1]} {name!r} has dtype {dtype} in the graph, "
                                  f"the manifest declares {spec.dtype}")
    precision = graph_precision(path)
    if precision != entry.precision:
        raise PolicyError(f"{path}: the graph is {precision}, the manifest declares precision {entry.precision}")


def load_manifest(folder: str | Path, *, check_files: bool = True) -> Manifest:
    """Read and validate `folder/policy.toml` and (unless check_files=False) its ONNX files.

    Raises PolicyError, naming the file and the mismatch, for: no manifest, bad TOML, unknown or missing
    keys, the wrong roles for the approach, role contracts, a missing ONNX file, a sha256 mismatch, or a
    graph whose input/output names, shapes or dtypes differ from the manifest.
    """
    folder = Path(folder)
    source = folder / MANIFEST
    data = read_toml(source, PolicyError, missing=f"no such file (is {folder} a policy folder?)")
    manifest = parse_manifest(data, str(source))
    manifest._folder = folder
    for role, entry in manifest.models.items():
        _check_contract(str(source), role, entry, manifest.input)
    if check_files:
        for role, entry in manifest.models.items():
            path = manifest.path(role)
            if not path.is_file():
                raise PolicyError(f"{path}: no such file (models.{role}.file in {source})")
            digest = sha256_file(path)
            if digest != entry.sha256:
                raise PolicyError(f"{path}: sha256 is {digest}, {source} says {entry.sha256} "
                                  "(file changed after export?)")
            check_onnx(path, entry)
    return manifest


# --- writing ----------------------------------------------------------------------------------------

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON string escapes are valid TOML basic-string escapes
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _is_flat(d: dict) -> bool:
    return all(not isinstance(v, dict) for v in d.values())


def _emit(d: dict, prefix: list[str], lines: list[str]) -> None:
    scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in d.items() if isinstance(v, dict)}
    if prefix and (scalars or not tables):
        lines.append("")
        lines.append("[" + ".".join(_key(p) for p in prefix) + "]")
    for k, v in scalars.items():
        lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in tables.items():
        if prefix and prefix[-1] == "metrics" or (v and _is_flat(v) and k in ("r2", "rmse", "pose_r2", "baseline_r2", "val_r2", "val_r2_without")):
            lines.append(f"{_key(k)} = {_value(v)}")  # small dicts of numbers read best inline
        else:
            _emit(v, prefix + [k], lines)


def to_toml(manifest: Manifest) -> str:
    data = manifest.model_dump(mode="json", exclude_none=True)
    lines: list[str] = []
    _emit(data, [], lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def write_manifest(manifest: Manifest, folder: str | Path) -> Path:
    """Write `folder/policy.toml` (and check that it reads back to the same manifest)."""
    text = to_toml(manifest)
    if parse_manifest(tomllib.loads(text)) != manifest:  # pragma: no cover - a bug in the writer
        raise PolicyError(f"{folder}: the manifest writer lost information")
    path = Path(folder) / MANIFEST
    return write_text_atomic(path, text)
