"""Probe of U-Net layouts for the training and sampling speed goals (docs/benchmarks.md).

Times, on one card: cuDNN's 3-D convolutions of the paper U-Net's finest level alone, in
NCDHW, in NDHWC (channels-last, weights too) and as conv2d over depth slices (two ways); the
``unet3d`` denoiser's forward (sampling: no autograd, batch --batch) eager and compiled in
both layouts, with bf16 weights, and compiled with its 3x3x3 convolutions as depth-slice
conv2d; the full training step (:class:`mdcore.train.step.Trainer`) compiled in both layouts
and with the slices; and where the GPU time of a compiled training step and a compiled
forward goes (``profile ...``: kernel time by kind, from ``torch.profiler``). Prints one
table. Run on the GPU machine by tools/benchmarks/gpu_session.sh (sections ``probe``,
``probe_train``, ``profile``); on a CPU it times the same variants.

    python tools/benchmarks/speed_probe.py --res 64 --preset paper --device cuda
"""

from __future__ import annotations

import argparse
import ast
import statistics
import time
import types
from collections.abc import Callable

import torch
import torch._inductor.config
import torch.nn.functional as F

from md_plugins.denoisers.channels_last import GroupNorm
from md_plugins.denoisers.unet3d import UNet3DConfig
from md_plugins.denoisers.unet3d_network import Stage
from mdcore import registry
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.train.config import TrainConfig
from mdcore.train.step import Trainer

CL = torch.channels_last_3d


def median_ms(run: Callable[[], object], device: torch.device, warmup: int, repeats: int) -> float:
    """Median wall time of ``run`` in milliseconds over ``repeats`` calls after ``warmup``
    (compilation, cuDNN's algorithm search), CUDA synchronised around each call."""
    cuda = device.type == "cuda"
    for _ in range(warmup):
        run()
    times = []
    for _ in range(repeats):
        if cuda:
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        run()
        if cuda:
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def random_grids(batch: int, vertices: int, device: torch.device) -> torch.Tensor:
    """[B, V, 4] grids like fitted records (sdf ±1, offsets uniform in [-1, 1]), seed 0."""
    g = torch.Generator().manual_seed(0)
    sdf = torch.where(torch.rand(batch, vertices, 1, generator=g) > 0.5, 1.0, -1.0)
    deform = torch.rand(batch, vertices, 3, generator=g) * 2 - 1
    return torch.cat([sdf, deform], dim=-1).to(device)


def build(res: int, preset: str, layout: str, device: torch.device):
    """``layout``: NCDHW or NDHWC (the lattice and the weights channels-last)."""
    grid = registry.get("grid", "bcc")(resolution=res)
    factory = registry.get("denoiser", "unet3d")
    model = factory(grid, factory.config_class.preset(preset)).to(device)
    model.channels_last = frozenset()
    if layout == "NDHWC":
        model = model.to(memory_format=CL)
    return grid, model


def slices_in(x: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """conv3d(x, w, padding=1) as one 3x3 conv2d over depth slices, each output slice reading
    its three input slices as 3C channels (the input stacked: 3x its memory). NDHWC in and out.
    :param x: [B, C, D, H, W]. :param w: [O, C, 3, 3, 3]. :returns: [B, O, D, H, W]."""
    b, c, d, h, wd = x.shape
    o = w.shape[0]
    xp = F.pad(x.permute(0, 2, 3, 4, 1), (0, 0, 0, 0, 0, 0, 1, 1))  # [B, D+2, H, W, C]
    stacked = torch.cat([xp[:, k : k + d] for k in range(3)], dim=-1)  # [B, D, H, W, 3C]
    w2 = w.permute(0, 2, 1, 3, 4).reshape(o, 3 * c, 3, 3)  # [O, kd * C, kh, kw]
    y = F.conv2d(
        stacked.reshape(b * d, h, wd, 3 * c).permute(0, 3, 1, 2),
        w2.contiguous(memory_format=torch.channels_last),
        bias,
        padding=1,
    )  # [B*D, O, H, W], NHWC in memory
    return y.permute(0, 2, 3, 1).reshape(b, d, h, wd, o).permute(0, 4, 1, 2, 3)


def slices_out(x: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """conv3d(x, w, padding=1) as one 3x3 conv2d of 3O outputs over every padded depth slice,
    output slice d summing the k-th third of slice d+k (the output stacked: one wider GEMM,
    N = 3O). NDHWC in and out. Shapes as :func:`slices_in`."""
    b, c, d, h, wd = x.shape
    o = w.shape[0]
    xp = F.pad(x.permute(0, 2, 3, 4, 1), (0, 0, 0, 0, 0, 0, 1, 1))  # [B, D+2, H, W, C]
    w2 = w.permute(2, 0, 1, 3, 4).reshape(3 * o, c, 3, 3)  # [kd * O, C, kh, kw]
    z = F.conv2d(
        xp.reshape(b * (d + 2), h, wd, c).permute(0, 3, 1, 2),
        w2.contiguous(memory_format=torch.channels_last),
        padding=1,
    )  # [B*(D+2), 3O, H, W], NHWC in memory
    z = z.permute(0, 2, 3, 1).reshape(b, d + 2, h, wd, 3, o)
    y = z[:, 0:d, ..., 0, :] + z[:, 1 : d + 1, ..., 1, :] + z[:, 2 : d + 2, ..., 2, :]
    if bias is not None:
        y = y + bias
    return y.permute(0, 4, 1, 2, 3)  # [B, O, D, H, W], NDHWC in memory


SLICES = {"2Din": slices_in, "2Dout": slices_out}


def use_slices(model: torch.nn.Module, how: str) -> None:
    """Every 3x3x3 stride-1 convolution of ``model`` runs as ``SLICES[how]`` (same weights)."""
    for module in model.modules():
        conv = isinstance(module, torch.nn.Conv3d) and module.kernel_size == (3, 3, 3)
        if conv and module.stride == (1, 1, 1):
            module.forward = lambda x, m=module: SLICES[how](x, m.weight, m.bias)


def conv_ms(args, c_in: int, c_out: int, layout: str, device) -> tuple[float, float]:
    """ms and TFLOP/s of one bf16 3x3x3 convolution at the finest level, batch --batch.

    ``layout``: NCDHW, NDHWC (weights too), or one of :data:`SLICES` (conv2d over depth
    slices, NDHWC), whose result is checked against fp32 conv3d."""
    size = args.res
    x = torch.randn(args.batch, c_in, size, size, size, device=device, dtype=torch.bfloat16)
    w = torch.randn(c_out, c_in, 3, 3, 3, device=device, dtype=torch.bfloat16) * 0.02
    if layout == "NCDHW":
        run = lambda: F.conv3d(x, w, padding=1)  # noqa: E731
    elif layout == "NDHWC":
        x, w = x.contiguous(memory_format=CL), w.contiguous(memory_format=CL)
        run = lambda: F.conv3d(x, w, padding=1)  # noqa: E731
    else:
        x = x.contiguous(memory_format=CL)
        run = lambda: SLICES[layout](x, w, None)  # noqa: E731
        ref = F.conv3d(x.float(), w.float(), padding=1)
        error = ((run().float() - ref).norm() / ref.norm()).item()
        print(f"conv {c_in}>{c_out} {layout}: relative error {error:.1e} against fp32 conv3d")
    ms = median_ms(run, device, 3, args.repeats)
    flops = 2 * args.batch * size**3 * c_in * c_out * 27
    return ms, flops / (ms * 1e-3) / 1e12


def forward_call(
    args, layout: str, compiled: bool, device, bf16_weights=False, slices=None
) -> Callable[[], None]:
    """One sampling forward of the U-Net (no autograd, bf16 autocast) at batch --batch."""
    grid, model = build(args.res, args.preset, layout, device)
    model.eval()
    if slices:
        use_slices(model, slices)
    if bf16_weights:
        model = model.to(torch.bfloat16)
    run = torch.compile(model) if compiled else model
    x = random_grids(args.batch, grid.num_verts, device)
    if bf16_weights:
        x = x.to(torch.bfloat16)
    t = torch.randint(0, 1000, (args.batch,), device=device)

    def call():
        with torch.no_grad(), torch.autocast(device.type, torch.bfloat16):
            run(x, t)

    return call


def forward_ms(args, layout: str, compiled: bool, device, bf16_weights=False, slices=None) -> float:
    call = forward_call(args, layout, compiled, device, bf16_weights, slices)
    return median_ms(call, device, 3, args.repeats)


def train_call(
    args, precision: str, layout: str, compiled: bool, device, slices=None
) -> Callable[[], object]:
    """One :class:`Trainer` step at batch --train-batch (each call the next step)."""
    grid, model = build(args.res, args.preset, layout, device)
    if slices:
        use_slices(model, slices)
    config = TrainConfig(batch=args.train_batch, precision=precision, compile=compiled)
    trainer = Trainer(model, NoiseSchedule(), config, device, channels_last=layout == "NDHWC")
    x = random_grids(args.train_batch, grid.num_verts, device)
    steps = iter(range(10_000))
    return lambda: trainer.step(x, next(steps))


def train_ms(args, precision: str, layout: str, compiled: bool, device, slices=None) -> float:
    call = train_call(args, precision, layout, compiled, device, slices)
    return median_ms(call, device, 4, args.repeats)


def use_torch_norm(module: torch.nn.Module) -> None:
    """Every GroupNorm of ``module`` runs ``nn.GroupNorm``'s forward, not the channels-last
    one of :mod:`md_plugins.denoisers.channels_last`."""
    for m in module.modules():
        if isinstance(m, GroupNorm):
            m.forward = types.MethodType(torch.nn.GroupNorm.forward, m)


def block_call(args, kind: str, layout: str, device, torch_norm: bool = False):
    """A compiled forward and backward (training mode, bf16 autocast) of one stage of the
    U-Net at batch --train-batch: ``res``, a residual block of the finest level, or
    ``attn``, a residual block and attention at the first attention size; ``torch_norm``:
    with ``nn.GroupNorm`` (:func:`use_torch_norm`)."""
    cfg = UNet3DConfig.preset(args.preset)
    sizes = cfg.level_sizes(args.res)
    level = (
        0 if kind == "res" else next(i for i, s in enumerate(sizes) if s in cfg.attn_resolutions)
    )
    c, size = cfg.level_channels()[level], sizes[level]
    stage = Stage(c, c, 4 * cfg.width, kind == "attn", cfg).to(device)
    if torch_norm:
        use_torch_norm(stage)
    h = torch.randn(args.train_batch, c, size, size, size, device=device, dtype=torch.bfloat16)
    if layout == "NDHWC":
        stage, h = stage.to(memory_format=CL), h.contiguous(memory_format=CL)
    h.requires_grad_()
    emb = torch.randn(args.train_batch, 4 * cfg.width, device=device)
    run = torch.compile(stage)

    def call():
        with torch.autocast(device.type, torch.bfloat16):
            out = run(h, emb)
        out.float().square().mean().backward()

    return call


def block_ms(args, kind: str, layout: str, device, torch_norm: bool = False) -> float:
    return median_ms(block_call(args, kind, layout, device, torch_norm), device, 3, args.repeats)


#: kernel-name fragments by kind, first match wins (cuDNN/CUTLASS names vary by card)
KINDS = (
    ("attention", ("flash", "fmha", "attention")),
    ("optimizer", ("adam", "multi_tensor", "foreach", "lerp")),
    ("conv wgrad", ("wgrad", "dgrad_engine", "bwd_filter", "wgrad_alg")),
    ("conv dgrad", ("dgrad", "bwd_data")),
    ("convolution", ("conv", "xmma", "implicit", "cudnn", "sm90", "sm80", "gemm", "cutlass")),
    ("triton (fused)", ("triton",)),
    ("copy / cast", ("copy", "elementwise_kernel", "cast", "fill")),
)


def kernel_kind(name: str) -> str:
    lowered = name.lower()
    for kind, fragments in KINDS:
        if any(fragment in lowered for fragment in fragments):
            return kind
    return "other"


def breakdown(call, device, calls: int = 3) -> float:
    """Profiles ``calls`` calls of ``call`` after a warm-up; prints the device time by kernel
    kind and the top kernels (on a CPU: the operators' own CPU time); returns ms per call."""
    from torch.profiler import ProfilerActivity, profile

    cuda = device.type == "cuda"
    for _ in range(3):
        call()
    if cuda:
        torch.cuda.synchronize(device)
    with profile(activities=[ProfilerActivity.CUDA if cuda else ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            call()
        if cuda:
            torch.cuda.synchronize(device)
    by_kind: dict[str, float] = {}
    by_name: dict[str, float] = {}
    for event in prof.key_averages():
        us = event.self_device_time_total if cuda else event.self_cpu_time_total
        if us > 0:
            by_name[event.key] = by_name.get(event.key, 0.0) + us
            kind = kernel_kind(event.key)
            by_kind[kind] = by_kind.get(kind, 0.0) + us
    total = sum(by_kind.values())
    for kind, us in sorted(by_kind.items(), key=lambda item: -item[1]):
        print(f"  {kind:16s} {us / calls / 1e3:8.1f} ms  {100 * us / total:5.1f}%")
    for name, us in sorted(by_name.items(), key=lambda item: -item[1])[:12]:
        print(f"    {us / calls / 1e3:7.2f} ms  {name[:100]}")
    return total / calls / 1e3


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--res", type=int, default=64)
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--train-batch", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--only", nargs="*", default=None, help="variant-name prefixes to run")
    parser.add_argument(
        "--inductor",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="torch._inductor.config settings for the compiled variants (Python literals)",
    )
    parser.add_argument(
        "--cudnn-limit",
        type=int,
        default=None,
        help="torch.backends.cudnn.benchmark_limit: algorithms cuDNN times (0: all)",
    )
    args = parser.parse_args()
    if args.cudnn_limit is not None:
        torch.backends.cudnn.benchmark_limit = args.cudnn_limit
    for setting in args.inductor:
        key, value = setting.split("=", 1)
        if not hasattr(torch._inductor.config, key):
            parser.error(f"torch {torch.__version__} has no inductor setting {key}")
        setattr(torch._inductor.config, key, ast.literal_eval(value))
    device = torch.device(args.device)
    torch.backends.cudnn.benchmark = device.type == "cuda"
    variants = {
        "conv 128>128 NCDHW": lambda: conv_ms(args, 128, 128, "NCDHW", device),
        "conv 128>128 NDHWC": lambda: conv_ms(args, 128, 128, "NDHWC", device),
        "conv 256>128 NCDHW": lambda: conv_ms(args, 256, 128, "NCDHW", device),
        "conv 256>128 NDHWC": lambda: conv_ms(args, 256, 128, "NDHWC", device),
        "conv 128>128 2Din": lambda: conv_ms(args, 128, 128, "2Din", device),
        "conv 256>128 2Din": lambda: conv_ms(args, 256, 128, "2Din", device),
        "conv 128>128 2Dout": lambda: conv_ms(args, 128, 128, "2Dout", device),
        "conv 256>128 2Dout": lambda: conv_ms(args, 256, 128, "2Dout", device),
        "fwd eager NCDHW": lambda: forward_ms(args, "NCDHW", False, device),
        "fwd eager NDHWC": lambda: forward_ms(args, "NDHWC", False, device),
        "fwd eager NCDHW bf16w": lambda: forward_ms(args, "NCDHW", False, device, True),
        "fwd compiled NCDHW": lambda: forward_ms(args, "NCDHW", True, device),
        "fwd compiled NDHWC": lambda: forward_ms(args, "NDHWC", True, device),
        "fwd compiled 2Din": lambda: forward_ms(args, "NDHWC", True, device, slices="2Din"),
        "fwd compiled 2Dout": lambda: forward_ms(args, "NDHWC", True, device, slices="2Dout"),
        "train compiled NCDHW": lambda: train_ms(args, "bf16", "NCDHW", True, device),
        "train compiled NDHWC": lambda: train_ms(args, "bf16", "NDHWC", True, device),
        "train compiled 2Din": lambda: train_ms(args, "bf16", "NDHWC", True, device, "2Din"),
        "train compiled 2Dout": lambda: train_ms(args, "bf16", "NDHWC", True, device, "2Dout"),
        "block res NCDHW": lambda: block_ms(args, "res", "NCDHW", device),
        "block res NDHWC torch norm": lambda: block_ms(args, "res", "NDHWC", device, True),
        "block res NDHWC": lambda: block_ms(args, "res", "NDHWC", device),
        "block attn NCDHW": lambda: block_ms(args, "attn", "NCDHW", device),
        "block attn NDHWC torch norm": lambda: block_ms(args, "attn", "NDHWC", device, True),
        "block attn NDHWC": lambda: block_ms(args, "attn", "NDHWC", device),
        "profile block res NDHWC torch norm": lambda: breakdown(
            block_call(args, "res", "NDHWC", device, True), device
        ),
        "profile block res NDHWC": lambda: breakdown(
            block_call(args, "res", "NDHWC", device), device
        ),
        "profile train compiled NCDHW": lambda: breakdown(
            train_call(args, "bf16", "NCDHW", True, device), device
        ),
        "profile train compiled NDHWC": lambda: breakdown(
            train_call(args, "bf16", "NDHWC", True, device), device
        ),
        "profile fwd compiled NDHWC": lambda: breakdown(
            forward_call(args, "NDHWC", True, device), device
        ),
        "train eager NCDHW": lambda: train_ms(args, "bf16", "NCDHW", False, device),
        "train fp32 eager NCDHW": lambda: train_ms(args, "fp32", "NCDHW", False, device),
    }
    rows = []
    for name, run in variants.items():
        if args.only and not any(name.startswith(prefix) for prefix in args.only):
            continue
        began = time.perf_counter()
        try:
            result = run()
        except torch.OutOfMemoryError:
            result = float("nan")
        ms, rate = result if isinstance(result, tuple) else (result, None)
        rows.append((name, ms, rate))
        print(f"{name}: {ms:.1f} ms ({time.perf_counter() - began:.0f} s with warm-up)", flush=True)
        if device.type == "cuda":
            torch.cuda.empty_cache()
    print(
        f"\n## probe: unet3d/{args.preset} R={args.res}, forward batch {args.batch}, "
        f"train batch {args.train_batch}, {device}"
        + (f", inductor {' '.join(args.inductor)}" if args.inductor else "")
        + (f", cuDNN limit {args.cudnn_limit}" if args.cudnn_limit is not None else "")
    )
    for name, ms, rate in rows:
        if rate is not None:
            extra = f"  {rate:.0f} TFLOP/s"
        elif name.startswith("fwd"):
            extra = f"  ddim100 s/shape {ms * 100 / args.batch / 1e3:.2f}"
        else:
            extra = ""
        print(f"{name:30s} {ms:9.1f} ms{extra}")


if __name__ == "__main__":
    main()
