"""The whole policy step at batch 1 on one thread: ONNX fp32 vs ONNX int8 vs PyTorch eager, interleaved.

    nice -n 5 python -m bench inference --policies policies/a1 policies/a2 policies/a3 \\
        --int8 policies/a1-int8 policies/a2-int8 policies/a3-int8 [--iterations 300] [--json PATH]

For each policy, one step is what the daemon does with a camera frame: preprocess a 640x480 BGR frame
(follower.video.preprocess), run the model(s), and controller C (A1) or M3 (A3). The variants run the same
step on the same frame in turn, one iteration each round, so a change of load on this machine hits all of
them alike. PyTorch eager runs follower.learn.models with the weights read back from the fp32 ONNX file
(follower.learn.from_onnx.module_from_onnx: the BatchNorms the export folded into their convolutions
become identities), averaging with the mirror image where the policy does (a batch of two), and its
largest difference to ONNX is printed. Prints p50/p99 of the whole step and of the model alone, the ratios to
PyTorch, and multiply-adds per step over the model's p50 time as a fraction of one core's peak at --ghz,
from the CPU's flags (fp32: 2 FMA ports x 16 lanes with AVX-512, x 8 with AVX2; int8: 2 ports x 64 with
AVX-512, x 32 with AVX2's vpmaddubsw).
OpenCV, PyTorch and ONNX Runtime each get one thread.

First, the session settings for the first policy's CNN, interleaved the same way at batch 1 and at the
batch of offline evaluation (256): ORT's default (ORT_ENABLE_ALL, with the NCHWc layout transformer),
ORT_ENABLE_ALL without it, ORT_ENABLE_EXTENDED, and the project's session (follower.policy.onnx.session,
NCHWc off where the CPU has AVX-512); and the same at batch 1 for the first int8 folder's CNN.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import torch

from bench import policy_folder, positive, standalone
from follower.core.controller import control
from follower.core.mirror import mirror_averaged, mirror_averaged_control
from follower.learn.from_onnx import module_from_onnx
from follower.policy.onnx import DISABLED_OPTIMIZERS, cpu_flags
from follower.policy.onnx import session as project_session
from follower.policy.registry import load_policy
from follower.video.preprocess import preprocess


def peak_macs_per_cycle() -> dict[str, int]:
    """One core's multiply-adds per cycle, fp32 and int8, from the CPU's flags (2 vector ports)."""
    wide = "avx512f" in cpu_flags()  # 512-bit vectors: 16 fp32 lanes, 64 int8 products (VNNI or vpmaddubsw)
    return {"fp32": 2 * (16 if wide else 8), "int8": 2 * (64 if wide else 32)}


PEAK_MACS_PER_CYCLE = peak_macs_per_cycle()


def multiply_adds(model: torch.nn.Module, *inputs) -> int:
    """Multiply-adds of one forward pass at batch 1 (convolutions and dense layers)."""
    total = 0

    def hook(module, args, out):
        nonlocal total
        if isinstance(module, torch.nn.Conv2d):
            kh, kw = module.kernel_size
            total += out.numel() * (module.in_channels // module.groups) * kh * kw
        elif isinstance(module, torch.nn.Linear):
            total += out.numel() * module.in_features

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    with torch.no_grad():
        model(*inputs)
    for h in handles:
        h.remove()
    return total


class TorchStep:
    """The policy's step in PyTorch eager: the same preprocessing and controller as the runtime."""

    def __init__(self, policy):
        self.approach = policy.manifest.approach
        self.mirror = policy.manifest.mirror_average
        self.params = policy.controller_params()
        training = policy.manifest.provenance.training if policy.manifest.provenance else {}
        self.nets = {role: module_from_onnx(policy.folder / e.file, role,
                                           getattr(training.get(role), "pose_head", None) or "cartesian")
                     for role, e in policy.manifest.models.items()}

    @torch.no_grad()
    def model(self, image: np.ndarray, odom: np.ndarray) -> np.ndarray:
        """The model(s) on one frame, mirror-averaged where the manifest says so, as the runtime does."""
        def m1(frames):
            return {"pose": self.nets["m1"](torch.from_numpy(np.ascontiguousarray(frames))).numpy()}

        def m2(frames, odometry):
            return self.nets["m2"](torch.from_numpy(np.ascontiguousarray(frames)), torch.from_numpy(odometry)).numpy()

        frames, o = image[None], odom[None]
        if self.approach == "A2":
            return (mirror_averaged_control(m2, frames, o) if self.mirror else m2(frames, o))[0]
        pose = (mirror_averaged(m1, frames) if self.mirror else m1(frames))["pose"]
        if self.approach == "A3":
            return self.nets["m3"](torch.from_numpy(pose.astype(np.float32)), torch.from_numpy(o))[0].numpy()
        return pose[0]

    def step(self, frame: np.ndarray, odom: np.ndarray):
        out = self.model(preprocess(frame), odom)
        return control(out.astype(np.float64), odom.astype(np.float64), **self.params) if self.approach == "A1" else out


def session_settings(path, batch: int, rounds: int) -> dict:
    """p50/p99 of one run at `batch` for each session setting, interleaved."""
    def plain(level=None, disabled=()):
        o = ort.SessionOptions()
        o.intra_op_num_threads, o.inter_op_num_threads, o.log_severity_level = 1, 1, 3
        if level is not None:
            o.graph_optimization_level = level
        return ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"], disabled_optimizers=list(disabled))

    project = "NCHWc off" if DISABLED_OPTIMIZERS else "NCHWc on"
    sessions = {"ORT default (ALL, NCHWc on)": plain(), "ALL, NCHWc off": plain(disabled=["NchwcTransformer"]),
                "ORT_ENABLE_EXTENDED": plain(ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED),
                f"project (this CPU: {project})": project_session(path)}
    rng = np.random.default_rng(1)
    feeds = {i.name: (rng.integers(0, 256, (batch, 60, 108, 3), dtype=np.uint8) if i.name == "image"
                      else rng.normal(size=(batch, *i.shape[1:])).astype(np.float32)) for i in plain().get_inputs()}
    ref = next(iter(sessions.values())).run(None, feeds)[0]
    times = {name: [] for name in sessions}
    for s in sessions.values():
        s.run(None, feeds)
    for i in range(rounds):
        names = list(sessions)[i % len(sessions):] + list(sessions)[: i % len(sessions)]
        for name in names:
            t0 = time.perf_counter()
            sessions[name].run(None, feeds)
            times[name].append(1000 * (time.perf_counter() - t0))
    base = pct(times["ORT default (ALL, NCHWc on)"], 50)
    print(f"\n{path} at batch {batch}, {rounds} interleaved rounds (one thread)")
    figures = {}
    for name, t in times.items():
        diff = float(np.max(np.abs(sessions[name].run(None, feeds)[0] - ref)))
        print(f"  {name:28s} p50 {pct(t, 50):8.2f} ms  p99 {pct(t, 99):8.2f} ms  per frame {pct(t, 50) / batch:6.3f} ms  "
              f"default/this {base / pct(t, 50):4.2f}x  max |diff| {diff:.1g}")
        figures[name] = {"p50_ms": pct(t, 50), "p99_ms": pct(t, 99), "per_frame_p50_ms": pct(t, 50) / batch,
                         "default_over_this_p50_x": base / pct(t, 50), "max_abs_diff_to_default_units": diff}
    return figures


def pct(a, q) -> float:
    return float(np.percentile(a, q))


def bench_policy(fp32_dir, int8_dir, iterations: int, ghz: float, frame: np.ndarray, odom: np.ndarray) -> dict:
    fp32, int8 = load_policy(fp32_dir), load_policy(int8_dir) if int8_dir else None
    eager = TorchStep(fp32)
    image = preprocess(frame)
    cnn = "m2" if fp32.manifest.approach == "A2" else "m1"
    macs = multiply_adds(eager.nets[cnn], torch.from_numpy(image[None]), *([torch.from_numpy(odom[None])] if cnn == "m2" else []))
    macs *= 2 if fp32.manifest.mirror_average else 1  # the frame and its mirror, in one batch
    onnx_raw = lambda p: (lambda: p.infer(image[None], odom[None]))  # noqa: E731 - the model(s) alone
    variants = {"onnx fp32": (lambda: fp32.step(preprocess(frame), odom), onnx_raw(fp32)),
                "pytorch eager": (lambda: eager.step(frame, odom), lambda: eager.model(image, odom))}
    variants["preprocess only"] = (lambda: preprocess(frame), lambda: None)
    if int8 is not None:
        variants["onnx int8"] = (lambda: int8.step(preprocess(frame), odom), onnx_raw(int8))
    ref = fp32.infer(image[None], odom[None])
    ref = ref.pose if fp32.manifest.approach == "A1" else ref.control
    diff = float(np.max(np.abs(eager.model(image, odom) - ref)))
    times = {name: ([], []) for name in variants}
    for step, model in variants.values():  # warm-up
        for _ in range(10):
            step(), model()
    for i in range(iterations):
        names = list(variants)
        names = names[i % len(names):] + names[: i % len(names)]  # rotate the order each round
        for name in names:
            step, model = variants[name]
            t0 = time.perf_counter()
            step()
            t1 = time.perf_counter()
            model()
            t2 = time.perf_counter()
            times[name][0].append(1000 * (t1 - t0))
            times[name][1].append(1000 * (t2 - t1))
    base = times["pytorch eager"]
    print(f"\n{fp32.name} ({fp32.manifest.approach}) vs {int8.name if int8 else '-'}: {macs / 1e6:.1f} M multiply-adds "
          f"per step ({cnn}{', mirror-averaged' if fp32.manifest.mirror_average else ''}); "
          f"PyTorch vs ONNX fp32 max |diff| {diff:.2g}; {iterations} interleaved rounds")
    print(f"  {'variant':14s} {'step p50':>9s} {'step p99':>9s} {'model p50':>10s} {'model p99':>10s} "
          f"{'eager/this p50':>15s} {'p99':>6s} {'% peak':>7s}")
    figures = {"multiply_adds_per_step_macs": macs, "pytorch_vs_onnx_fp32_max_abs_diff_units": diff,
               "int8": int8.name if int8 else None, "variants": {}}
    for name, (step, model) in times.items():
        if name == "preprocess only":
            print(f"  {name:14s} {pct(step, 50):7.2f}ms {pct(step, 99):7.2f}ms   (640x480 BGR -> 108x60 RGB, INTER_AREA)")
            figures["variants"][name] = {"step_p50_ms": pct(step, 50), "step_p99_ms": pct(step, 99)}
            continue
        precision = "int8" if "int8" in name else "fp32"
        peak = PEAK_MACS_PER_CYCLE[precision] * ghz * 1e9
        fraction = macs / (pct(model, 50) / 1000) / peak
        print(f"  {name:14s} {pct(step, 50):7.2f}ms {pct(step, 99):7.2f}ms {pct(model, 50):8.2f}ms {pct(model, 99):8.2f}ms "
              f"{pct(base[0], 50) / pct(step, 50):14.2f}x {pct(base[0], 99) / pct(step, 99):5.2f}x "
              f"{100 * fraction:6.1f}% ({precision})")
        figures["variants"][name] = {
            "step_p50_ms": pct(step, 50), "step_p99_ms": pct(step, 99), "model_p50_ms": pct(model, 50),
            "model_p99_ms": pct(model, 99), "eager_over_this_p50_x": pct(base[0], 50) / pct(step, 50),
            "eager_over_this_p99_x": pct(base[0], 99) / pct(step, 99), f"{precision}_peak_pct": 100 * fraction}
    return figures


def cpu_ghz() -> float:
    try:
        mhz = [float(line.split(":")[1]) for line in open("/proc/cpuinfo") if line.startswith("cpu MHz")]
    except OSError:
        mhz = []
    return round(max(mhz) / 1000, 2) if mhz else 2.5


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", nargs="+", type=policy_folder, default=["policies/a1", "policies/a2", "policies/a3"])
    parser.add_argument("--int8", nargs="*", type=policy_folder, default=[], help="the int8 folders, in the order of --policies")
    parser.add_argument("--iterations", type=positive(int), default=300)
    parser.add_argument("--ghz", type=positive(float, high=10.0), default=cpu_ghz(),
                        help="core clock for the peak figures (/proc/cpuinfo)")
    parser.add_argument("--settings-rounds", type=int, default=200, help="batch-1 rounds of the settings comparison (0: skip)")
    parser.add_argument("--batch-rounds", type=int, default=6, help="batch-256 rounds (0: skip)")
    args = parser.parse_args(argv)
    if args.int8 and len(args.int8) != len(args.policies):
        parser.error("give one --int8 folder per --policies folder")
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    frame = np.ascontiguousarray(np.repeat(np.repeat(frame[::8, ::8], 8, 0), 8, 1))  # some spatial structure
    odom = np.array([0.3, -0.2], dtype=np.float32)
    print(f"torch {torch.__version__}, onnxruntime {ort.__version__}, 1 thread, peak at {args.ghz} GHz "
          f"({PEAK_MACS_PER_CYCLE['fp32']} fp32 / {PEAK_MACS_PER_CYCLE['int8']} int8 multiply-adds per cycle); load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}; "
          f"{os.cpu_count()} CPUs")
    first = load_policy(args.policies[0]).manifest
    cnn = first.folder / first.models["m2" if "m2" in first.models else "m1"].file
    figures = {"peak_ghz": args.ghz, "settings": {}, "policies": {}}
    if args.settings_rounds > 0:
        figures["settings"][f"{first.name} fp32, batch 1"] = session_settings(cnn, 1, args.settings_rounds)
    if args.int8 and args.settings_rounds > 0:  # the quantized graph under the same settings
        q = load_policy(args.int8[0]).manifest
        figures["settings"][f"{q.name} int8, batch 1"] = session_settings(
            q.folder / q.models["m2" if "m2" in q.models else "m1"].file, 1, args.settings_rounds)
    if args.batch_rounds > 0:
        figures["settings"][f"{first.name} fp32, batch 256"] = session_settings(cnn, 256, args.batch_rounds)
    for i, folder in enumerate(args.policies):
        figures["policies"][Path(folder).name] = bench_policy(folder, args.int8[i] if args.int8 else None,
                                                              args.iterations, args.ghz, frame, odom)
    print(f"\nload average at the end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
