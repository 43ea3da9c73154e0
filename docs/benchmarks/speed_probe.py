"""Probe of U-Net layouts for the training and sampling speed goals (docs/benchmarks.md).

Times the ``unet3d`` denoiser's forward (sampling: no autograd, batch --batch) and the full
training step (:class:`mdcore.train.loop.Trainer`) with and without channels-last 3-D
activations, eager and compiled, and prints one table. Run on the GPU machine by
docs/benchmarks/gpu_session.sh (section ``probe``); on a CPU it times the same variants.

    python docs/benchmarks/speed_probe.py --res 64 --preset paper --device cuda
"""

from __future__ import annotations

import argparse
import time

import torch

from md_cli.bench.table import median_ms
from md_cli.bench.train import random_grids
from mdcore import registry
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.train.loop import TrainConfig, Trainer


def build(res: int, preset: str, channels_last: bool, device: torch.device):
    grid = registry.get("grid", "bcc")(resolution=res)
    factory = registry.get("denoiser", "unet3d")
    model = factory(grid, factory.config_class.preset(preset)).to(device)
    model.channels_last = frozenset({device.type}) if channels_last else frozenset()
    return grid, model


def forward_ms(args, channels_last: bool, compiled: bool, device) -> float:
    grid, model = build(args.res, args.preset, channels_last, device)
    model.eval()
    run = torch.compile(model) if compiled else model
    x = random_grids(args.batch, grid.num_verts, device)
    t = torch.randint(0, 1000, (args.batch,), device=device)

    def call():
        with torch.no_grad(), torch.autocast(device.type, torch.bfloat16):
            run(x, t)

    return median_ms(call, device, 3, args.repeats)


def train_ms(args, precision: str, channels_last: bool, compiled: bool, device) -> float:
    grid, model = build(args.res, args.preset, channels_last, device)
    config = TrainConfig(batch=args.train_batch, precision=precision, compile=compiled)
    trainer = Trainer(model, NoiseSchedule(), config, device)
    x = random_grids(args.train_batch, grid.num_verts, device)
    steps = iter(range(10_000))
    return median_ms(lambda: trainer.step(x, next(steps)), device, 4, args.repeats)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--res", type=int, default=64)
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--train-batch", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--only", nargs="*", default=None, help="variant names to run")
    args = parser.parse_args()
    device = torch.device(args.device)
    variants = {
        "fwd bf16 eager": lambda: forward_ms(args, False, False, device),
        "fwd bf16 eager CL": lambda: forward_ms(args, True, False, device),
        "fwd bf16 compiled CL": lambda: forward_ms(args, True, True, device),
        "fwd bf16 compiled": lambda: forward_ms(args, False, True, device),
        "train fp32 eager": lambda: train_ms(args, "fp32", False, False, device),
        "train bf16 compiled CL": lambda: train_ms(args, "bf16", True, True, device),
        "train bf16 compiled": lambda: train_ms(args, "bf16", False, True, device),
    }
    rows = []
    for name, run in variants.items():
        if args.only and name not in args.only:
            continue
        began = time.perf_counter()
        try:
            ms = run()
        except torch.OutOfMemoryError:
            ms = float("nan")
        rows.append((name, ms, time.perf_counter() - began))
        print(f"{name}: {ms:.1f} ms ({rows[-1][2]:.0f} s with warm-up)", flush=True)
        if device.type == "cuda":
            torch.cuda.empty_cache()
    print(
        f"\n## probe: unet3d/{args.preset} R={args.res}, forward batch {args.batch}, "
        f"train batch {args.train_batch}, {device}"
    )
    for name, ms, _ in rows:
        per_shape = ms * 100 / args.batch / 1e3 if name.startswith("fwd") else None
        extra = f"  ddim100 s/shape {per_shape:.2f}" if per_shape is not None else ""
        print(f"{name:26s} {ms:9.1f} ms{extra}")


if __name__ == "__main__":
    main()
