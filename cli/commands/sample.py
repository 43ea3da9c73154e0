"""``md sample``: a trained run in, mesh files, grid records and a preview out."""

from __future__ import annotations

import json
from pathlib import Path

import click

from md_cli.options import component_option, device_option
from mdcore.errors import MdError

FORMATS = ("obj", "ply", "glb")


@click.command("sample")
@click.argument("run", type=click.Path(path_type=Path))
@click.option("--out", "-o", required=True, type=click.Path(path_type=Path), help="Output folder.")
@click.option("--n", "count", default=16, show_default=True, type=click.IntRange(1))
@component_option("sampler")
@click.option("--steps", default=100, show_default=True, type=click.IntRange(1))
@click.option("--eta", type=click.FloatRange(0, 1), help="DDIM noise (0: deterministic).")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0))
@click.option("--batch", default=8, show_default=True, type=click.IntRange(1))
@device_option
@click.option("--precision", type=click.Choice(["fp32", "bf16"]), default="fp32")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="obj", show_default=True)
@click.option(
    "--refine/--no-refine",
    default=True,
    show_default=True,
    help="Regenerate the offsets with the rounded SDFs held fixed.",
)
@click.option(
    "--cleanup/--raw",
    default=True,
    show_default=True,
    help="Remove small parts and Laplacian-smooth (lambda 0.25, 5 steps).",
)
@click.option("--ema/--no-ema", default=True, show_default=True, help="EMA or raw weights.")
@click.option("--preview/--no-preview", default=True, show_default=True)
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
) -> None:
    """Sample N shapes from a trained RUN (a folder md train wrote).

    Writes OUT/sample_XXXX.<format> (one mesh per sample), OUT/sample_XXXX.safetensors (the
    grid state, readable by md extract), OUT/preview.png and OUT/samples.jsonl (seed,
    sampler, steps, faces, seconds per sample). Sample i starts from seed SEED + i, so the
    same seed gives the same files on the same device.

    \b
    Example:
      md sample runs/chairs --n 16 --out samples
      md sample runs/chairs --n 64 --sampler ddpm --steps 1000 --batch 32 --device cuda -o s
    """
    from tqdm import tqdm

    from mdcore.diffusion.sampling import SampleConfig, sample
    from mdcore.geometry.cleanup import CleanupConfig
    from mdcore.train.checkpoint import load_checkpoint

    if out.exists() and not out.is_dir():
        raise MdError(f"--out {out} is a file; give a folder")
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
    )
    checkpoint = load_checkpoint(run, device, ema=ema)
    batches = -(-count // batch)
    with tqdm(total=batches * steps * (2 if refine else 1), desc="sample", unit="step") as bar:
        samples = sample(
            checkpoint.model,
            checkpoint.grid,
            checkpoint.schedule,
            count,
            config,
            deform_scale=checkpoint.config.deform_scale,
            device=device,
            on_step=bar.update,
        )
    lines = _write(samples, out, fmt, run, config, checkpoint)
    if preview and any(not s.mesh.is_empty for s in samples):
        from mdcore.render.sheets import render_sheet

        shown = [s.mesh for s in samples if not s.mesh.is_empty][:8]
        render_sheet(shown, out / "preview.png", views=4, size=160, device=device)
    empty = [s for s in samples if s.mesh.is_empty]
    for s in empty:
        click.echo(f"sample {s.index} (seed {s.seed}) came out empty: no surface", err=True)
    click.echo(
        f"{len(samples) - len(empty)} meshes, {len(empty)} empty, "
        f"{sum(line['seconds'] for line in lines) / len(lines):.2f} s per sample -> {out}"
    )


def _write(samples, out: Path, fmt: str, run: Path, config, checkpoint) -> list[dict]:
    from mdcore.atomic import atomic_write_text
    from mdcore.geometry.mesh_io import save_mesh
    from mdcore.records.record import GridRecord, save_record

    lines = []
    for s in samples:
        stem = f"sample_{s.index:04d}"
        record = GridRecord(
            sdf=s.x[:, 0],
            deform=s.x[:, 1:],
            grid=checkpoint.grid.name,
            resolution=checkpoint.grid.resolution,
            deform_scale=checkpoint.config.deform_scale,
            metadata={
                "run": str(run),
                "seed": s.seed,
                "sampler": config.sampler,
                "steps": config.steps,
                "step": checkpoint.config.step,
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
