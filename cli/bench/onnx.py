"""``md bench onnx``: the exported denoiser in onnxruntime against torch, both on the CPU.

RUN is exported (``md export``'s code, parity check included) to a temp folder. Each batch
size then gets one row: milliseconds per denoiser call in torch and in onnxruntime and their
ratio; a last table times the whole torch-free runtime path per mesh.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import click
import torch
from tqdm import tqdm

from md_cli.bench.table import Measured, measured_table, median_ms
from md_cli.options import SAMPLING, ManyValues, component_option
from mdcore.diffusion.config import SampleConfig

CPU = torch.device("cpu")


def interleaved_ms(calls: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median ms of each call, taking turns call by call: on a shared 2-core machine the load
    changes by the second, and turns make both sides of a ratio see the same load."""
    for call in calls.values():  # warm-up: weight packing, memory arenas
        call()
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            times[name].append(median_ms(call, CPU, 0, 1))
    return {name: sorted(values)[len(values) // 2] for name, values in times.items()}


def time_denoiser(
    model: torch.nn.Module, onnx, batch: int, repeats: int, threads: int | None
) -> Measured:
    """One row: ms per denoiser call at ``batch`` in torch (no_grad) and onnxruntime."""
    g = torch.Generator().manual_seed(batch)
    x = torch.randn(batch, onnx.grid.num_verts, 4, generator=g)
    t = torch.randint(0, 1000, (batch,), generator=g)
    x_np, t_np = x.numpy(), t.numpy()
    with torch.no_grad():
        ms = interleaved_ms(
            {"torch ms": lambda: model(x, t), "ort ms": lambda: onnx(x_np, t_np)},
            repeats,
        )
    row = Measured({"batch": str(batch), "threads": str(threads or "default")})
    row.values.update(ms)
    return row


def time_runtime(onnx, n: int, config: SampleConfig) -> Measured:
    """Seconds per mesh of the runtime's pipeline, all ``n`` in one batch: sampling (with
    refinement: two passes of the steps), then extraction and clean-up."""
    pipeline = onnx.pipeline(dataclasses.replace(config, batch=n))
    began = time.perf_counter()
    states = pipeline.states(range(n))
    sampled = time.perf_counter()
    meshes = pipeline.meshes(states)
    done = time.perf_counter()
    config = pipeline.config
    row = Measured({"n": str(n), "sampler": config.sampler, "steps": str(config.steps)})
    row.values["sample s/mesh"] = (sampled - began) / n
    row.values["extract s/mesh"] = (done - sampled) / n
    row.values["total s/mesh"] = (done - began) / n
    row.note = f"{sum(not m.is_empty for m in meshes)} of {n} non-empty"
    return row


def format_tables(denoiser_rows: list[Measured], runtime_row: Measured) -> str:
    def ratio(row: Measured) -> str:
        return f"{row.values['ort ms'] / row.values['torch ms']:.2f}x"

    calls = measured_table(
        denoiser_rows, {"torch ms": ".2f", "ort ms": ".2f"}, ("ort/torch", ratio)
    )
    spec = {"sample s/mesh": ".4f", "extract s/mesh": ".4f", "total s/mesh": ".4f"}
    return calls + "\n\n" + measured_table([runtime_row], spec)


@click.command("onnx")
@click.argument("run", type=click.Path(path_type=Path))
@click.option("--batch", cls=ManyValues, type=click.IntRange(1), default=(1, 4), show_default=True)
@click.option(
    "--threads",
    type=click.IntRange(1),
    help="CPU threads for torch and onnxruntime alike [default: each library's own].",
)
@click.option("--steps", default=SAMPLING.steps, show_default=True, type=int, help="Runtime path.")
@click.option("--n", type=click.IntRange(1), default=2, show_default=True, help="Runtime meshes.")
@component_option("sampler", help="Runtime path: a registered sampler, or auto.")
@click.option(
    "--repeats", type=click.IntRange(1), default=5, show_default=True, help="Timed calls."
)
def command(run, batch, threads, steps, n, sampler, repeats) -> None:
    """Time RUN's denoiser in torch and in onnxruntime on the CPU, and the runtime per mesh.

    RUN is exported to a temp folder first (as md export does, parity check included). The
    first table has one row per --batch: torch ms and ort ms are the medians of --repeats
    calls after one warm-up, the two libraries taking turns call by call so that both see
    the same machine load; ort/torch is their ratio (below 1: onnxruntime is faster). The
    second times python -m md_exporters.runtime's path for --n meshes in one batch: sampling
    (--steps steps, twice with refinement), then extraction and clean-up, in seconds per
    mesh.

    \b
    Example:
      md bench onnx runs/chairs --batch 1 4 --threads 2 --steps 10
    """
    from md_exporters.export import export_onnx
    from md_exporters.runtime import OnnxModel
    from mdcore import registry
    from mdcore.train.checkpoint import load_checkpoint

    config = dataclasses.replace(SAMPLING, sampler=sampler, steps=steps)
    registry.pick("sampler", sampler, CPU)  # an unknown name fails before the export
    if threads is not None:
        torch.set_num_threads(threads)
    model = load_checkpoint(run, CPU).model
    with tempfile.TemporaryDirectory(prefix="md-bench-onnx-") as folder:
        click.echo(f"exporting {run} ...", err=True)
        path = Path(folder) / "model.onnx"
        export_onnx(run, path)
        onnx = OnnxModel.load(path, threads=threads)
        rows = []
        for b in tqdm(batch, desc="bench onnx", file=sys.stderr, leave=False):
            rows.append(time_denoiser(model, onnx, b, repeats, threads))
        runtime_row = time_runtime(onnx, n, config)
    click.echo(format_tables(rows, runtime_row))
