"""Training throughput of M1 on this CPU: images/s for each precision and memory layout.

    python -m bench train_speed [--steps 12] [--threads 2] [--model m1] [--accuracy] [--json PATH]

Each variant runs full training steps (uint8 NHWC batch of 64 -> flip -> forward -> summed MAE ->
backward -> Adam) on random data held as uint8, after warm-up steps. Prints one line per variant and the
one the trainer uses (follower.learn.train.PRECISION / CHANNELS_LAST). `--accuracy` also trains M1 for a few
epochs on a small learnable toy dataset (follower.learn.toydata) in fp32 and in bf16, same seed, and prints
the validation loss of each, to check that bf16 costs no accuracy. Shared machines are noisy: the
figures are orders of magnitude; run twice before trusting a 10% difference.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from bench import positive, standalone
from follower.learn import models
from follower.learn import train as T


def measure(kind: str, precision: str, channels_last: bool, steps: int, warmup: int, batch: int) -> float:
    torch.manual_seed(0)
    model = models.build(kind)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    n = batch * 4
    images = torch.randint(0, 256, (n, 60, 108, 3), dtype=torch.uint8)
    odom = torch.randn(n, 2)
    target = torch.randn(n, 4)
    times = []
    for step in range(warmup + steps):
        i = (step % 4) * batch
        img = images[i : i + batch]
        if not channels_last:
            img = img.permute(0, 3, 1, 2).contiguous().permute(0, 2, 3, 1)  # NCHW memory behind the NHWC view
        t0 = time.perf_counter()
        with T.autocast(precision):
            out = model(img) if kind == "m1" else model(img, odom[i : i + batch])
        loss = T.summed_mae(out.float(), target[i : i + batch])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step >= warmup:
            times.append(time.perf_counter() - t0)
    times.sort()
    median = times[len(times) // 2]
    return batch / median


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="m1", choices=["m1", "m2"])
    p.add_argument("--steps", type=positive(int), default=12)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--batch", type=positive(int, high=4096), default=64)
    p.add_argument("--threads", type=positive(int, high=256), default=2)
    p.add_argument("--accuracy", action="store_true", help="also compare fp32 and bf16 validation loss")
    p.add_argument("--epochs", type=positive(int), default=8, help="epochs of the accuracy check")
    p.add_argument("--frames", type=positive(int), default=240, help="frames per toy session (3 sessions, 1 for test)")
    p.add_argument("--skip-speed", action="store_true", help="only the accuracy check")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, batch {args.batch}, model {args.model}, "
          f"median of {args.steps} steps after {args.warmup} warm-up")
    figures: dict = {}
    if not args.skip_speed:
        results = {}
        for precision in ("fp32", "bf16"):
            for channels_last in (False, True):
                ips = measure(args.model, precision, channels_last, args.steps, args.warmup, args.batch)
                layout = "channels_last" if channels_last else "contiguous"
                results[(precision, channels_last)] = ips
                print(f"  {precision:5s} {layout:14s} {ips:7.1f} images/s", flush=True)
        chosen = (T.PRECISION, T.CHANNELS_LAST)
        layout = "channels_last" if T.CHANNELS_LAST else "contiguous"
        print(f"chosen: {T.PRECISION} {layout} ({results[chosen]:.1f} images/s)")
        figures["images_per_s"] = {f"{pr} {'channels_last' if cl else 'contiguous'}": v for (pr, cl), v in results.items()}
        figures["chosen"] = f"{T.PRECISION} {layout}"
    if args.accuracy or args.skip_speed:
        figures["accuracy"] = accuracy(args.epochs, args.frames)
    return figures


def accuracy(epochs: int, frames: int) -> dict:
    import tempfile
    from pathlib import Path

    from follower.learn.toydata import write_toy_dataset

    with tempfile.TemporaryDirectory() as tmp:
        data = write_toy_dataset(Path(tmp) / "toy.h5", sessions=3, frames=frames, test=1, seed=1)
        print(f"accuracy check: M1, toy dataset of 3 x {frames} frames, {epochs} epochs, seed 0, "
              "validation = summed MAE of (x, y, z, theta) in fp32 vs bf16", flush=True)
        figures = {}
        for precision in ("fp32", "bf16"):
            cfg = T.TrainConfig(model="m1", data=str(data), out=str(Path(tmp) / precision), epochs_max=epochs,
                                val_frames=300, precision=precision)
            r = T.train(cfg, progress=False, echo=None)
            curve = " ".join(f"{h['val_loss']:.3f}" for h in r.history)
            print(f"  {precision:5s} best val {r.best_val:.4f} (epoch {r.best_epoch}), {r.train_seconds:.0f} s; val per epoch: {curve}", flush=True)
            figures[precision] = {"best_val_loss": r.best_val, "best_epoch_count": r.best_epoch, "train_s": r.train_seconds,
                                  "val_per_epoch_loss": [h["val_loss"] for h in r.history]}
        return figures


if __name__ == "__main__":
    sys.exit(standalone(__file__))
