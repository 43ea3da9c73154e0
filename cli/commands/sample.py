"""``md sample``: a trained run in, mesh files, grid records and a preview out."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import click

from md_cli.options import (
    COMPILE_NOTE,
    SEED,
    check_out_folder,
    cleanup_option,
    component_option,
    device_option,
    ema_option,
    mesh_format_option,
    overwrite_option,
    precision_option,
    refine_option,
    run_or_bundled,
)
from mdcore.errors import MdError


@dataclass(frozen=True)
class Source:
    """What the records say they came from: the model's grid, deform scale and step."""

    grid: str
    resolution: int
    deform_scale: float
    step: int


@click.command("sample")
@click.argument("run", required=False, type=click.Path(path_type=Path))
@click.option("--out", "-o", required=True, type=click.Path(path_type=Path), help="Output folder.")
@click.option("--n", "count", default=16, show_default=True, type=click.IntRange(1))
@component_option("sampler")
@click.option("--steps", default=100, show_default=True, type=click.IntRange(1))
@click.option("--eta", type=click.FloatRange(0, 1), help="DDIM noise (0: deterministic).")
@click.option("--seed", default=0, show_default=True, type=SEED)
@click.option("--batch", default=8, show_default=True, type=click.IntRange(1))
@device_option
@precision_option
@mesh_format_option
@refine_option()
@cleanup_option
@ema_option
@click.option("--preview/--no-preview", default=True, show_default=True)
@click.option(
    "--compile/--no-compile",
    "compile_",
    default=False,
    show_default=True,
    help="Run the network through torch.compile: minutes first, then faster steps (a GPU "
    "and many samples).",
)
@overwrite_option
def command(
    run,
    out,
    count,
    sampler,
    steps,
    eta,
    seed,
    batch,
    device,
    precision,
    fmt,
    refine,
    cleanup,
    ema,
    preview,
    compile_,
    overwrite,
) -> None:
    """Sample N shapes from a trained RUN (a folder md train wrote, or a model.onnx that md
    export wrote); without RUN, from the bundled chair model (docs/model-card.md).

    Writes OUT/sample_XXXX.<format> (one mesh per sample), OUT/sample_XXXX.safetensors (the
    grid state, readable by md extract), OUT/preview.png and OUT/samples.jsonl (seed,
    sampler, steps, faces, seconds per sample). Sample i starts from seed SEED + i, so the
    same seed gives the same files on the same device.

    A RUN ending in .onnx is sampled by the torch-free runtime (numpy + onnxruntime on the
    CPU, the model.json beside it read for grid and schedule); with a deterministic sampler
    (ddim, eta 0) it gives the run's shapes. --precision, --no-ema and --compile do not apply
    to it: the export fixed the first two, and onnxruntime runs it.

    \b
    Example:
      md sample --n 8 --out chairs
      md sample runs/chairs --n 16 --out samples
      md sample runs/chairs --n 64 --sampler ddpm --steps 1000 --batch 32 --device cuda -o s
      md sample runs/chairs --n 512 --batch 16 --device cuda --precision bf16 --compile -o s
      md sample chairs.onnx --n 4 --steps 50 --out samples
    """
    from tqdm import tqdm

    from mdcore.diffusion.sampling import SampleConfig
    from mdcore.geometry.cleanup import CleanupConfig

    check_out_folder(out, "samples.jsonl", overwrite)
    run = run_or_bundled(run, ema)
    from mdcore import registry

    sampler = registry.pick("sampler", sampler, device)
    options = (("eta", eta),) if eta is not None else ()
    config = SampleConfig(
        sampler=sampler,
        steps=steps,
        options=options,
        refine=refine,
        cleanup=CleanupConfig() if cleanup else None,
        precision=precision,
        batch=batch,
        seed=seed,
        compile=compile_,
    )
    onnx = run.suffix == ".onnx"
    if onnx and (precision != "fp32" or not ema or compile_):
        raise MdError(
            f"{run} is an ONNX export, whose weights and precision md export fixed and which "
            "onnxruntime runs; drop --precision, --no-ema and --compile, or sample the run "
            "folder"
        )
    model = _load(run, onnx, device, ema)  # a RUN that is not one fails before the bar
    if compile_:
        click.echo(COMPILE_NOTE)
    batches = -(-count // batch)
    with tqdm(total=batches * steps * (2 if refine else 1), desc="sample", unit="step") as bar:
        if onnx:
            samples, source = _sample_onnx(model, count, config, bar.update)
        else:
            samples, source = _sample_run(model, count, config, device, bar.update)
    lines = _write(samples, out, fmt, run, config, source)
    if preview and any(not s.mesh.is_empty for s in samples):
        from md_cli import components
        from mdcore.render.sheets import render_sheet

        shown = [s.mesh for s in samples if not s.mesh.is_empty][:8]
        backend = components.renderer("auto", device)
        render_sheet(shown, out / "preview.png", backend, views=4, size=160)
    empty = [s for s in samples if s.mesh.is_empty]
    for s in empty:
        click.echo(f"sample {s.index} (seed {s.seed}) came out empty: no surface", err=True)
    click.echo(
        f"{len(samples) - len(empty)} meshes, {len(empty)} empty, "
        f"{sum(line['seconds'] for line in lines) / len(lines):.2f} s per sample -> {out}"
    )


def _load(run: Path, onnx: bool, device, ema: bool):
    """The run's checkpoint, or for an .onnx RUN the torch-free runtime's model."""
    if onnx:
        from md_exporters.runtime import OnnxModel

        return OnnxModel.load(run)
    from mdcore.train.checkpoint import load_checkpoint

    return load_checkpoint(run, device, ema=ema)


def _sample_run(checkpoint, count: int, config, device, on_step):
    """The torch pipeline on a run's checkpoint: samples and their source."""
    from mdcore.diffusion.sampling import sample

    samples = sample(
        checkpoint.model,
        checkpoint.grid,
        checkpoint.schedule,
        count,
        config,
        deform_scale=checkpoint.config.deform_scale,
        device=device,
        on_step=on_step,
    )
    grid = checkpoint.grid
    deform_scale = checkpoint.config.deform_scale
    return samples, Source(grid.name, grid.resolution, deform_scale, checkpoint.config.step)


def _sample_onnx(model, count: int, config, on_step):
    """The torch-free runtime on an export (an ``OnnxModel``), batch by batch as the torch
    pipeline goes (sample i from seed ``config.seed + i``), its numpy results turned into the
    same samples."""
    import torch

    from mdcore.diffusion.sampling import Sample
    from mdcore.geometry.mesh import Mesh

    samples = []
    for start in range(0, count, config.batch):
        seeds = [config.seed + i for i in range(start, min(count, start + config.batch))]
        began = time.perf_counter()
        states = model.sample_states(
            len(seeds),
            sampler=config.sampler,
            steps=config.steps,
            seed=seeds[0],
            batch=len(seeds),
            refine=config.refine,
            options=dict(config.options),
            progress=on_step,
        )
        meshes = model.to_meshes(states, cleanup=config.cleanup is not None)
        seconds = (time.perf_counter() - began) / len(seeds)
        for i, (state, mesh) in enumerate(zip(states, meshes, strict=True)):
            mesh = Mesh(
                torch.as_tensor(mesh.verts, dtype=torch.float32), torch.as_tensor(mesh.faces)
            )
            samples.append(Sample(start + i, seeds[i], torch.from_numpy(state), mesh, seconds))
    meta = model.meta
    grid = meta["grid"]
    source = Source(grid["name"], int(grid["resolution"]), meta["deform_scale"], meta["step"])
    return samples, source


def _write(samples, out: Path, fmt: str, run: Path, config, source: Source) -> list[dict]:
    from mdcore.atomic import atomic_write_text
    from mdcore.geometry.mesh_io import save_mesh
    from mdcore.records.record import GridRecord, save_record

    lines = []
    for s in samples:
        stem = f"sample_{s.index:04d}"
        record = GridRecord(
            sdf=s.x[:, 0],
            deform=s.x[:, 1:],
            grid=source.grid,
            resolution=source.resolution,
            deform_scale=source.deform_scale,
            metadata={
                "run": str(run),
                "seed": s.seed,
                "sampler": config.sampler,
                "steps": config.steps,
                "step": source.step,
            },
        )
        save_record(out / f"{stem}.safetensors", record)
        mesh_file = None
        if not s.mesh.is_empty:
            mesh_file = f"{stem}.{fmt}"
            save_mesh(s.mesh, out / mesh_file)
        lines.append(
            {
                "index": s.index,
                "seed": s.seed,
                "sampler": config.sampler,
                "steps": config.steps,
                "refine": config.refine,
                "faces": s.mesh.num_faces,
                "mesh": mesh_file,
                "record": f"{stem}.safetensors",
                "seconds": round(s.seconds, 4),
            }
        )
    text = "".join(json.dumps(line, sort_keys=True) + "\n" for line in lines)
    atomic_write_text(out / "samples.jsonl", text)
    return lines
