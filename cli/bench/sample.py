"""``md bench sample``: seconds per batch and per shape of the generation loop.

Random weights stand in for a trained run (the time does not depend on them): the loop is
the generation pipeline's (``md sample``'s), one pass of the sampler over its steps with the
denoiser, without refinement (which runs the same pass a second time) and without
extraction.
"""

from __future__ import annotations

import itertools
import statistics
import sys
import time

import click
from tqdm import tqdm

from md_cli.bench.table import Measured, measured_table, sync
from md_cli.options import ManyValues, component_option, device_option
from mdcore import registry
from mdcore.diffusion.config import SampleConfig
from mdcore.diffusion.denoiser import PRECISIONS
from mdcore.diffusion.pipeline import Pipeline
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.diffusion.torch_pipeline import TorchPredictor
from mdcore.errors import MdError


def _model(denoiser: str, preset: str, grid, device):
    factory = registry.get("denoiser", denoiser)
    return factory(grid, factory.config_class.preset(preset)).to(device).eval()


def time_sampling(
    predictor, grid, sampler: str, steps: int, batch: int, device, refine: bool = False
) -> list[float]:
    """Seconds of each step of one batch through the pipeline's loop (after a one-step
    warm-up), the device synchronised after every step (a step is a whole network call:
    the sync costs no overlap worth counting, and a slow step, such as a recompilation,
    shows). The first step's time includes the batch's starting noise, drawn on the host;
    with ``refine``, the second pass's steps follow the first's (each draws the
    replacement's noise on the host, one stream a sample)."""
    ends = []

    def lap() -> None:
        sync(device)
        ends.append(time.perf_counter())

    def pipeline(steps: int) -> Pipeline:
        config = SampleConfig(sampler=sampler, steps=steps, refine=refine, batch=batch)
        return Pipeline.create(
            predictor,
            grid,
            NoiseSchedule(),
            sampler=(sampler, registry.get("sampler", sampler)),
            extractor=None,  # the loop alone: no extraction
            deform_scale=1.0,
            config=config,
        )

    pipeline(1).states(range(batch))
    timed = pipeline(steps)
    lap()
    timed.states(range(batch), on_step=lap)
    return [b - a for a, b in itertools.pairwise(ends)]


@click.command("sample")
@click.option("--res", default=64, show_default=True, type=click.IntRange(4))
@component_option("denoiser")
@click.option("--preset", default="paper", show_default=True)
@click.option("--sampler", "samplers", cls=ManyValues, default=("ddim",), show_default=True)
@click.option(
    "--steps",
    cls=ManyValues,
    type=click.IntRange(1),
    default=(100,),
    show_default=True,
    help="steps per sampler, in the order of --sampler (one value: all)",
)
@click.option("--batch", default=4, show_default=True, type=click.IntRange(1))
@click.option("--precision", type=click.Choice(PRECISIONS), default="fp32", show_default=True)
@click.option("--compile", "compile_", is_flag=True, help="torch.compile the denoiser.")
@click.option(
    "--refine/--no-refine",
    default=False,
    show_default=True,
    help="Time refinement's second pass too (as md sample runs by default).",
)
@device_option
def command(
    res, denoiser, preset, samplers, steps, batch, precision, compile_, refine, device
) -> None:
    """Time the generation loop: seconds per batch and per shape, random weights.

    s/batch is the wall time of the whole loop, ms/step its median step; steady is the
    s/shape of a loop whose every step took the median, what it costs once warm (a compiled
    denoiser that recompiles mid-loop shows as an s/shape above steady). One pass, as
    before refinement; --refine times both, as md sample runs them.

    \b
    Example:
      md bench sample --res 16 --preset tiny --sampler ddim ddpm --steps 20 100 --device cpu
      md bench sample --res 64 --preset paper --sampler ddpm ddim --steps 1000 100 \\
          --batch 16 --precision bf16 --compile --device cuda
    """
    if len(steps) not in (1, len(samplers)):
        raise MdError(f"give one --steps value or one per sampler ({len(samplers)})")
    steps = steps * len(samplers) if len(steps) == 1 else steps
    for name in samplers:
        registry.get("sampler", name)  # unknown names fail before any timing
    denoiser = registry.pick("denoiser", denoiser, device)
    grid = registry.get("grid", registry.pick("grid", "auto", device))(resolution=res)
    predictor = TorchPredictor(
        _model(denoiser, preset, grid, device), precision=precision, compile=compile_
    )
    rows = []
    with tqdm(total=len(samplers), desc="bench sample", file=sys.stderr, leave=False) as bar:
        for name, n in zip(samplers, steps, strict=True):
            row = Measured(
                {
                    "grid": grid.key,
                    "denoiser": f"{denoiser}/{preset}",
                    "sampler": name,
                    "steps": str(n),
                    "batch": str(batch),
                    "precision": precision + (" compiled" if compile_ else ""),
                    "passes": "2" if refine else "1",
                    "device": str(device),
                }
            )
            laps = time_sampling(predictor, grid, name, n, batch, device, refine)
            row.values["s/batch"] = sum(laps)
            row.values["s/shape"] = sum(laps) / batch
            row.values["ms/step"] = statistics.median(laps) * 1e3
            row.values["steady"] = statistics.median(laps) * len(laps) / batch
            rows.append(row)
            bar.update()
    formats = {"s/batch": ".3f", "s/shape": ".3f", "ms/step": ".1f", "steady": ".3f"}
    click.echo(measured_table(rows, formats))
