"""``md bench onnx``: the exported denoiser in onnxruntime against torch, both on the CPU.

RUN is exported (``md export``'s code, parity check included) to a temp folder. Each provider
and batch size then gets one row: milliseconds per denoiser call in torch and in onnxruntime
and their ratio; a last table times generation end to end, torch's against each provider's.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click
import torch
from tqdm import tqdm

from md_cli.bench.table import Measured, measured_table, median_ms
from md_cli.options import SAMPLING, ManyValues, component_option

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
    model: torch.nn.Module, exports: dict[str, Any], batch: int, repeats: int
) -> list[Measured]:
    """One row per provider: ms per denoiser call at ``batch`` in torch (no_grad) and in
    onnxruntime, all of them taking turns."""
    first = next(iter(exports.values()))
    g = torch.Generator().manual_seed(batch)
    x = torch.randn(batch, first.grid.num_verts, 4, generator=g)
    t = torch.randint(0, 1000, (batch,), generator=g)
    x_np, t_np = x.numpy(), t.numpy()
    calls: dict[str, Callable[[], object]] = {"torch": lambda: model(x, t)}
    for name, onnx in exports.items():
        calls[name] = lambda onnx=onnx: onnx(x_np, t_np)
    with torch.no_grad():
        ms = interleaved_ms(calls, repeats)
    rows = []
    for name in exports:
        row = Measured({"provider": name, "batch": str(batch)})
        row.values.update({"torch ms": ms["torch"], "ort ms": ms[name]})
        rows.append(row)
    return rows


def time_generation(label: str, pipeline, n: int) -> Measured:
    """Seconds to generate ``n`` shapes end to end with ``pipeline`` (one batch): sampling,
    then extraction and clean-up, then writing the meshes (to a temp folder)."""
    from mdcore.geometry.mesh_io import save_mesh

    with tempfile.TemporaryDirectory(prefix="md-bench-onnx-") as folder:
        began = time.perf_counter()
        states = pipeline.states(range(n))
        sampled = time.perf_counter()
        meshes = pipeline.meshes(states)
        extracted = time.perf_counter()
        for i, mesh in enumerate(meshes):
            if not mesh.is_empty:
                save_mesh(mesh, Path(folder) / f"sample_{i:04d}.obj")
        done = time.perf_counter()
    config = pipeline.config
    row = Measured(
        {"path": label, "n": str(n), "sampler": config.sampler, "steps": str(config.steps)}
    )
    row.values["sample s"] = sampled - began
    row.values["extract s"] = extracted - sampled
    row.values["write s"] = done - extracted
    row.values["total s"] = done - began
    row.note = f"{sum(not m.is_empty for m in meshes)} of {n} non-empty"
    return row


def format_tables(call_rows: list[Measured], generation_rows: list[Measured]) -> str:
    def ratio(row: Measured) -> str:
        return f"{row.values['ort ms'] / row.values['torch ms']:.2f}x"

    calls = measured_table(call_rows, {"torch ms": ".2f", "ort ms": ".2f"}, ("ort/torch", ratio))
    torch_total = generation_rows[0].values["total s"]

    def against_torch(row: Measured) -> str:
        return f"{row.values['total s'] / torch_total:.2f}x  {row.note}"

    spec = {"sample s": ".3f", "extract s": ".3f", "write s": ".3f", "total s": ".3f"}
    generation = measured_table(generation_rows, spec, ("/torch  note", against_torch))
    return calls + "\n\n" + generation


@click.command("onnx")
@click.argument("run", type=click.Path(path_type=Path))
@click.option("--batch", cls=ManyValues, type=click.IntRange(1), default=(1, 8), show_default=True)
@click.option(
    "--provider",
    "provider_names",
    cls=ManyValues,
    default=("installed",),
    show_default=True,
    help="onnxruntime providers to time (installed: every one md knows that is installed).",
)
@click.option(
    "--threads",
    type=click.IntRange(1),
    help="CPU threads for torch and onnxruntime alike [default: each library's own].",
)
@click.option("--steps", default=SAMPLING.steps, show_default=True, type=int, help="Generation.")
@click.option("--n", type=click.IntRange(1), default=8, show_default=True, help="Shapes generated.")
@component_option("sampler", help="Generation: a registered sampler, or auto.")
@click.option(
    "--repeats", type=click.IntRange(1), default=5, show_default=True, help="Timed calls."
)
def command(run, batch, provider_names, threads, steps, n, sampler, repeats) -> None:
    """Time RUN's denoiser in torch and in onnxruntime on the CPU, and generation end to end.

    RUN is exported to a temp folder first (as md export does, parity check included). The
    first table has one row per provider and --batch: torch ms and ort ms are the medians of
    --repeats calls after one warm-up, torch and every provider taking turns call by call so
    that all see the same machine load; ort/torch is their ratio (below 1: onnxruntime is
    faster). The second generates --n shapes in one batch end to end (sampling with --steps
    steps, extraction and clean-up, writing the meshes) in seconds: first md sample's torch
    pipeline on the CPU, then the runtime's on each provider, each against torch's total.
    The line before the tables says which provider auto picks.

    \b
    Example:
      md bench onnx runs/chairs --batch 1 8 --threads 2
      md bench onnx runs/chairs --provider cpu openvino --n 8 --steps 10
    """
    from md_exporters.export import export_onnx
    from md_exporters.providers import check_provider, installed
    from md_exporters.runtime import OnnxModel
    from mdcore import registry
    from mdcore.diffusion.torch_pipeline import from_run
    from mdcore.train.checkpoint import load_checkpoint

    config = dataclasses.replace(SAMPLING, sampler=sampler, steps=steps, batch=n)
    registry.pick("sampler", sampler, CPU)  # an unknown name fails before the export
    names = installed() if provider_names == ("installed",) else list(provider_names)
    for name in names:
        check_provider(name)
    if threads is not None:
        torch.set_num_threads(threads)
    model = load_checkpoint(run, CPU).model
    with tempfile.TemporaryDirectory(prefix="md-bench-onnx-") as folder:
        click.echo(f"exporting {run} ...", err=True)
        path = Path(folder) / "model.onnx"
        export_onnx(run, path)
        auto = OnnxModel.load(path, threads=threads).provider
        click.echo(f"auto picks the {auto} provider", err=True)
        exports = {name: OnnxModel.load(path, threads=threads, provider=name) for name in names}
        rows = []
        for b in tqdm(batch, desc="bench onnx", file=sys.stderr, leave=False):
            rows.extend(time_denoiser(model, exports, b, repeats))
        generation = [time_generation("torch", from_run(run, config, device=CPU), n)]
        for name, onnx in exports.items():
            generation.append(time_generation(f"ort {name}", onnx.pipeline(config), n))
    click.echo(format_tables(rows, generation))
