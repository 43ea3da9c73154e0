"""``md bench train``: milliseconds per training step, throughput, memory and FLOP utilisation.

Random grids stand in for a dataset, so any grid size can be timed without fitting. The step
is the one ``md train`` runs (:class:`mdcore.train.step.Trainer`): noise, forward, backward,
clipping, Adam, EMA.
"""

from __future__ import annotations

import dataclasses
import sys

import click
import torch
from torch.utils.flop_counter import FlopCounterMode
from tqdm import tqdm

import mdcore
from md_cli.bench.table import median_ms, text_table
from md_cli.options import ManyValues, component_option, device_option
from mdcore import registry
from mdcore.diffusion.denoiser import PRECISIONS
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError
from mdcore.train.config import TrainConfig
from mdcore.train.step import Trainer

#: dense peak TFLOP/s by a fragment of ``torch.cuda.get_device_name()``, first match wins
#: (NVIDIA datasheets; SXM parts unless named)
PEAK_TFLOPS: tuple[tuple[str, dict[str, float]], ...] = (
    ("H100 PCIe", {"bf16": 756.0, "tf32": 378.0, "fp32": 51.0}),
    ("H100 NVL", {"bf16": 835.0, "tf32": 418.0, "fp32": 60.0}),
    ("H100", {"bf16": 989.0, "tf32": 494.0, "fp32": 67.0}),
    ("H200", {"bf16": 989.0, "tf32": 494.0, "fp32": 67.0}),
    ("A100", {"bf16": 312.0, "tf32": 156.0, "fp32": 19.5}),
)


def peak_kind(precision: str) -> str:
    """The peak an fp32 run is held to: cuDNN runs fp32 convolutions as TF32 unless told
    not to, and the U-Net's FLOPs are nearly all convolutions."""
    if precision == "fp32" and torch.backends.cudnn.allow_tf32:
        return "tf32"
    return precision


def known_peak(device: torch.device, precision: str) -> tuple[float, str] | None:
    """(TFLOP/s, what kind) for this device and precision from :data:`PEAK_TFLOPS`."""
    if device.type != "cuda":
        return None
    name = torch.cuda.get_device_name(device)
    kind = peak_kind(precision)
    for fragment, peaks in PEAK_TFLOPS:
        if fragment in name:
            return peaks[kind], kind
    return None


def random_grids(batch: int, vertices: int, device: torch.device) -> torch.Tensor:
    """[B, V, 4] grids like fitted records: sdf ±1, offsets uniform in [-1, 1]."""
    g = torch.Generator().manual_seed(0)
    sdf = torch.where(torch.rand(batch, vertices, 1, generator=g) > 0.5, 1.0, -1.0)
    deform = torch.rand(batch, vertices, 3, generator=g) * 2 - 1
    return torch.cat([sdf, deform], dim=-1).to(device)


def step_flops(model: torch.nn.Module, x: torch.Tensor) -> int:
    """FLOPs of one forward and backward pass of the network on ``x`` [B, V, 4]."""
    t = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
    with FlopCounterMode(display=False) as counter:
        model(x, t).float().square().mean().backward()
    model.zero_grad(set_to_none=True)
    return counter.get_total_flops()


def activation_bytes(model: torch.nn.Module, x: torch.Tensor) -> int:
    """Bytes of the tensors one forward pass on ``x`` [B, V, 4] keeps for its backward, the
    weights not counted: a training step's activation memory, on any device (each storage
    counted once)."""
    weights = {w.untyped_storage().data_ptr() for w in model.parameters()}
    kept: dict[int, int] = {}

    def pack(tensor: torch.Tensor) -> torch.Tensor:
        storage = tensor.untyped_storage()
        if storage.data_ptr() not in weights:
            kept[storage.data_ptr()] = storage.nbytes()
        return tensor

    t = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        loss = model(x, t).float().square().mean()
    loss.backward()
    model.zero_grad(set_to_none=True)
    return sum(kept.values())


@dataclasses.dataclass
class Row:
    labels: dict[str, str]
    ms: float = 0.0
    flops: int = 0
    peak_mib: float | None = None
    activations: int = 0
    peak: tuple[float, str] | None = None
    note: str = ""

    def cells(self) -> list[str]:
        if self.note:
            return [*self.labels.values(), *["-"] * 7, self.note]
        batch = int(self.labels["batch"])
        achieved = self.flops / (self.ms * 1e-3) / 1e12
        mfu = f"{100 * achieved / self.peak[0]:.1f}%" if self.peak else "-"
        peak = f"{self.peak[0]:g} ({self.peak[1]})" if self.peak else "- (unknown)"
        memory = f"{self.peak_mib:.0f}" if self.peak_mib is not None else "-"
        return [
            *self.labels.values(),
            f"{self.ms:.1f}",
            f"{batch / (self.ms * 1e-3):.2f}",
            memory,
            f"{self.activations / 2**20:.1f}",
            f"{self.flops / 1e9:.4g}",
            f"{achieved:.3g}",
            mfu,
            peak,
        ]


HEADER = [
    *("ms/step", "samples/s", "peak MiB", "act MiB", "GFLOP/step", "TFLOP/s", "MFU"),
    "peak TFLOP/s",
]


def time_training(
    grid, name: str, preset: str, config: TrainConfig, device: torch.device, warmup: int
) -> Row:
    """One row: a fresh network, ``warmup`` untimed steps, then the median of ``steps``."""
    labels = {
        "grid": grid.key,
        "denoiser": f"{name}/{preset}",
        "batch": str(config.batch),
        "precision": config.precision,
        "compile": "yes" if config.compile else "no",
        "device": str(device),
    }
    row = Row(labels)
    factory = mdcore.get("denoiser", name)
    try:
        model = factory(grid, factory.config_class.preset(preset)).to(device)
        x = random_grids(config.batch, grid.num_verts, device)
        row.flops = step_flops(model, x)
        row.activations = activation_bytes(model, x)
        trainer = Trainer(model, NoiseSchedule(), config, device)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        steps = iter(range(warmup + config.steps))
        row.ms = median_ms(lambda: trainer.step(x, next(steps)), device, warmup, config.steps)
        if device.type == "cuda":
            row.peak_mib = torch.cuda.max_memory_allocated(device) / 2**20
    except torch.OutOfMemoryError:
        row.note = "skipped: out of memory"
    except MdError as exc:
        row.note = f"skipped: {exc}"
    return row


@click.command("train")
@component_option("denoiser")
@click.option("--preset", default="small", show_default=True, help="Denoiser preset.")
@click.option(
    "--res", cls=ManyValues, type=int, default=(32,), show_default=True, help="Grid sizes R."
)
@click.option("--batch", cls=ManyValues, type=click.IntRange(1), default=(4,), show_default=True)
@click.option(
    "--precision",
    cls=ManyValues,
    type=click.Choice(PRECISIONS),
    default=("fp32",),
    show_default=True,
)
@click.option("--compile", "compiled", is_flag=True, help="torch.compile the network.")
@click.option("--steps", type=click.IntRange(1), default=20, show_default=True, help="Timed.")
@click.option("--warmup", type=click.IntRange(1), default=3, show_default=True, help="Untimed.")
@click.option(
    "--peak-tflops",
    type=click.FloatRange(min=0, min_open=True),
    help="The device's peak TFLOP/s for MFU [default: a table of known GPUs].",
)
@component_option("grid")
@device_option
def command(
    denoiser, preset, res, batch, precision, compiled, steps, warmup, peak_tflops, grid, device
) -> None:
    """Time md train's step on random grids and print a table.

    ms/step is the median of --steps steps after --warmup steps (CUDA synchronised): noise,
    forward, backward, gradient clipping, Adam and the EMA update. samples/s is batch over
    that. peak MiB is torch.cuda.max_memory_allocated (CPU: -); act MiB, on any device, the
    tensors one forward pass keeps for its backward (the weights not counted). GFLOP/step
    counts the network's forward and backward FLOPs with torch.utils.flop_counter; MFU is
    TFLOP/s over the device's dense peak: --peak-tflops, else a table of known GPUs (H100,
    H200, A100; bf16 rows against the bf16 peak, fp32 rows against TF32, which cuDNN uses for
    fp32 convolutions by default). On a CPU or an unknown GPU the peak and MFU are "-".
    Use --warmup 10 or more with --compile: the first steps compile.

    \b
    Example:
      md bench train --denoiser unet3d --preset tiny --res 16 --batch 4 --device cpu
      md bench train --denoiser unet3d --preset paper --res 64 --batch 4 \\
          --precision fp32 bf16 --steps 20 --device cuda
    """
    name = registry.pick("denoiser", denoiser, device)
    mdcore.get("denoiser", name).config_class.preset(preset)  # an unknown one fails here, once
    make_grid = mdcore.get("grid", registry.pick("grid", grid, device))
    rows: list[Row] = []
    settings = [(r, b, p) for r in res for b in batch for p in precision]
    with tqdm(total=len(settings), desc="bench train", file=sys.stderr, leave=False) as bar:
        for r, b, p in settings:
            config = TrainConfig(batch=b, precision=p, compile=compiled, steps=steps, warmup=1)
            row = time_training(make_grid(r), name, preset, config, device, warmup)
            if peak_tflops is not None:
                row.peak = (peak_tflops, "--peak-tflops")
            else:
                row.peak = known_peak(device, p)
            rows.append(row)
            if device.type == "cuda":
                torch.cuda.empty_cache()
            bar.update()
    lines = [[*rows[0].labels, *HEADER], *(row.cells() for row in rows)]
    click.echo(text_table(lines))
