"""int8 policies: `follower quantize` makes a loadable policy folder close to its fp32 source, calibrated on
training frames only, whose manifest says so and is refused when it lies."""

from __future__ import annotations

import re
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime.quantization")

from follower.cli import main  # noqa: E402
from follower.config import parse_config  # noqa: E402
from follower.learn import export as E  # noqa: E402
from follower.learn import train as T  # noqa: E402
from follower.dataset import Dataset  # noqa: E402
from follower.learn.quantize import QuantizeError, quantize_policy  # noqa: E402
from follower.learn.toydata import write_toy_dataset  # noqa: E402
from follower.policy.base import PolicyError  # noqa: E402
from follower.files import sha256_file  # noqa: E402
from follower.policy.manifest import graph_precision, load_manifest  # noqa: E402
from follower.policy.registry import load_policies, load_policy  # noqa: E402


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("quantize")
    data = write_toy_dataset(root / "toy.h5", sessions=4, frames=24, test=1)
    cfg = T.TrainConfig(model="m1", data=str(data), out=str(root / "m1"), epochs_max=1, batch_size=16)
    T.train(cfg, progress=False, echo=None)
    fp32 = root / "policies" / "a1"
    E.export_policy("A1", {"m1": root / "m1"}, fp32, metrics=False, echo=lambda m: None)
    lines = []
    int8 = root / "policies" / "a1-int8"
    quantize_policy(fp32, int8, calibration=data, frames=64, echo=lines.append)
    return root, data, fp32, int8, lines


def test_the_int8_folder_is_a_policy_whose_manifest_says_int8_and_how_it_was_calibrated(folders):
    root, data, fp32, int8, lines = folders
    m, source = load_manifest(int8), load_manifest(fp32)
    assert sorted(p.name for p in int8.iterdir()) == ["README.md", "m1.onnx", "policy.toml"]
    assert m.name == "a1-int8" and m.approach == "A1" and m.controller == source.controller
    assert m.models["m1"].precision == "int8" and source.models["m1"].precision == "fp32"
    assert graph_precision(int8 / "m1.onnx") == "int8" and graph_precision(fp32 / "m1.onnx") == "fp32"
    q = m.quantization
    assert q.format == "QDQ" and q.weights == "int8 per-channel" and q.source == str(fp32)
    assert q.source_sha256 == {"m1": source.models["m1"].sha256}
    # calibrated on the 3 training sessions, never on the test session
    assert q.calibration.sessions == 3 and q.calibration.frames == 64 and q.calibration.dataset == str(data)
    assert m.metrics is None  # the fp32 model's metrics are not carried over
    # auto: both range methods were tried on other training frames, and the closer one kept
    assert q.calibration.method in ("minmax", "percentile") and q.calibration.check_frames == 8
    tried = [float(m.group(2)) for line in lines if (m := re.search(r"m1 \((minmax|percentile)\): .* RMS difference (\S+)", line))]
    # printed to 3 places, stored to 4: they differ by up to 5e-4 + 5e-5
    assert len(tried) == 2 and q.calibration.rms_difference == pytest.approx(min(tried), abs=6e-4)
    assert "## Quantization" in (int8 / "README.md").read_text()


def test_int8_outputs_stay_close_to_fp32_on_real_frames(folders):
    root, data, fp32, int8, _ = folders
    with Dataset(data) as ds:
        test = ds.test_sessions()[0]
        images, odom = ds.read(test, "image")[:6], ds.read(test, "odom")[:6]
    a, b = load_policy(fp32), load_policy(int8)
    pa = a.infer(images, odom).pose
    pb = b.infer(images, odom).pose
    assert pb.shape == pa.shape == (6, 4) and np.all(np.isfinite(pb))
    # Within 2% of the outputs' size: 1% held with AVX-512 VNNI's int8 kernels; AVX2's (vpmaddubsw,
    # whose 16-bit pair sums saturate) put this toy model 1.4% off (an AMD EPYC). The policies' R² on
    # the unseen users stayed within 0.01 of fp32 on both CPUs (BENCHMARKS.md).
    assert np.abs(pb - pa).max() <= 0.02 * np.abs(pa).max()
    assert not np.array_equal(pa, pb)  # it is a different (quantized) graph, not a copy


def test_the_daemon_config_picks_the_int8_policy_like_any_other(folders):
    root, *_ = folders
    config = parse_config({"policies": {"dir": str(root / "policies"), "load": ["a1", "a1-int8"], "active": "a1-int8"}})
    policies = load_policies(config.policies.dir, config.policies.load)
    out = policies["a1-int8"].step(np.full((60, 108, 3), 100, np.uint8), (0.1, 0.0))
    assert out.control.shape == (4,) and np.all(np.isfinite(out.control)) and out.pose.shape == (4,)


def _copy(folder, tmp_path):
    dst = tmp_path / "p"
    shutil.copytree(folder, dst)
    return dst


def test_a_manifest_calling_an_int8_graph_fp32_is_refused(folders, tmp_path):
    p = _copy(folders[3], tmp_path)
    text = (p / "policy.toml").read_text()
    text = text.replace('precision = "int8"\n', "")
    text = text[: text.index("[quantization]")]
    (p / "policy.toml").write_text(text)
    with pytest.raises(PolicyError, match=r"m1\.onnx: the graph is int8, the manifest declares precision fp32"):
        load_manifest(p)


def test_a_manifest_calling_an_fp32_graph_int8_is_refused(folders, tmp_path):
    root, data, fp32, int8, _ = folders
    p = _copy(int8, tmp_path)
    shutil.copyfile(fp32 / "m1.onnx", p / "m1.onnx")
    text = (p / "policy.toml").read_text()
    (p / "policy.toml").write_text(text.replace(sha256_file(int8 / "m1.onnx"), sha256_file(fp32 / "m1.onnx")))
    with pytest.raises(PolicyError, match=r"m1\.onnx: the graph is fp32, the manifest declares precision int8"):
        load_manifest(p)


def test_int8_without_its_quantization_record_is_refused(folders, tmp_path):
    p = _copy(folders[3], tmp_path)
    text = (p / "policy.toml").read_text()
    (p / "policy.toml").write_text(text[: text.index("[quantization]")])
    with pytest.raises(PolicyError, match=r"int8 models \['m1'\] need \[quantization\]"):
        load_manifest(p)


def test_calibration_on_a_file_of_test_sessions_only_is_refused(folders, tmp_path, capsys):
    root, data, fp32, *_ = folders
    only_test = write_toy_dataset(tmp_path / "test.h5", sessions=2, frames=8, test=2)
    with pytest.raises(QuantizeError, match="every session is a test session"):
        quantize_policy(fp32, tmp_path / "x", calibration=only_test)
    args = ["quantize", str(fp32), "--calibration", str(only_test), "--out", str(tmp_path / "y")]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "every session is a test session" in err and "\n" not in err
    assert not (tmp_path / "y").exists()


def test_an_int8_policy_is_not_quantized_again(folders, tmp_path):
    root, data, _, int8, _ = folders
    with pytest.raises(QuantizeError, match="already int8"):
        quantize_policy(int8, tmp_path / "z", calibration=data)


def test_theta_across_the_seam_behind_the_head_is_no_disagreement():
    from follower.learn.quantize import output_disagreement

    a = np.array([[1.5, 0.1, 0.0, 3.1], [1.4, -0.2, 0.1, 0.5], [1.6, 0.0, 0.05, -1.0]])
    b = a.copy()
    b[0, 3] = 3.1 - 2 * np.pi  # the same heading
    assert output_disagreement("m1", a, b) == pytest.approx((0.0, 0.0), abs=1e-9)
    b[1, 3] += 0.3
    rms, worst = output_disagreement("m1", a, b)
    assert worst == pytest.approx(0.3) and rms > 0
    assert output_disagreement("m2", a, b)[1] == pytest.approx(2 * np.pi)  # a control has no seam


def test_the_last_dense_layer_and_the_last_feature_sum_stay_float(folders):
    """float_layers' choice reaches the graph: those layers read float weights, every other conv int8 ones."""
    import onnx

    from follower.learn.quantize import float_layers

    root, data, fp32, int8, _ = folders
    keep = float_layers(fp32 / "m1.onnx")
    graph = onnx.load(str(int8 / "m1.onnx")).graph
    producer = {out: n.op_type for n in graph.node for out in n.output}
    layers = {n.name: n for n in graph.node if n.op_type in ("Conv", "Gemm")}
    assert len(keep) == 3 and set(keep) <= set(layers)  # the last Gemm, the last block's conv2 and shortcut
    assert [n.op_type for n in map(layers.get, keep)] == ["Gemm", "Conv", "Conv"]
    for name, node in layers.items():
        quantized = producer.get(node.input[1]) == "DequantizeLinear"
        assert quantized == (name not in keep), name
