"""``md sample``: a trained run in, mesh files, grid records and a preview out."""

from __future__ import annotations

from pathlib import Path

import click

from md_cli.options import (
    COMPILE_NOTE,
    SEED,
    check_out_folder,
    generating_options,
    out_folder_option,
    sample_config,
    sampling_options,
)

#: the log of a sample set, one line per sample
LOG = "samples.jsonl"


@click.command("sample")
@click.argument("run", required=False, type=click.Path(path_type=Path))
@out_folder_option
@click.option("--n", "count", default=16, show_default=True, type=click.IntRange(1))
@sampling_options()
@click.option("--seed", default=0, show_default=True, type=SEED)
@generating_options
@click.option("--preview/--no-preview", default=True, show_default=True)
@click.option(
    "--compile/--no-compile",
    "compile_",
    default=False,
    show_default=True,
    help="Run the network through torch.compile: minutes first, then faster steps (a GPU "
    "and many samples).",
)
def command(
    run, out, count, seed, device, precision, fmt, ema, preview, compile_, overwrite, **sampling
) -> None:
    """Sample N shapes from a trained RUN (a folder md train wrote, or a model.onnx that md
    export wrote); without RUN, from the bundled chair model (docs/model-card.md).

    Writes OUT/sample_XXXX.<format> (one mesh per sample), OUT/sample_XXXX.safetensors (the
    grid state, readable by md extract), OUT/preview.png and OUT/samples.jsonl (seed,
    sampler, steps, faces, seconds per sample). Sample i starts from seed SEED + i and
    depends on its seed, sampler and steps alone (not on --batch): the same seed gives the
    same files on the same device.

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

    from md_cli.pipelines import open_pipeline
    from mdcore.records.sample_set import SampleSet

    check_out_folder(out, LOG, overwrite)
    config = sample_config(**sampling)
    pipeline = open_pipeline(
        run, config, device=device, precision=precision, compile=compile_, ema=ema
    )  # a RUN that is not one fails before the bar
    if compile_:
        click.echo(COMPILE_NOTE)
    config = pipeline.config
    written = SampleSet(out, LOG, grid=pipeline.grid, deform_scale=pipeline.deform_scale, fmt=fmt)
    settings = {"sampler": config.sampler, "steps": config.steps}
    shown, empty = [], []  # the preview's meshes, the samples with no surface
    with tqdm(total=pipeline.total_steps(count), desc="sample", unit="step") as bar:
        for s in pipeline.generate(range(seed, seed + count), on_step=bar.update):
            written.write(
                f"sample_{s.index:04d}",
                s.x,
                s.mesh,
                record={**pipeline.about, "seed": s.seed, **settings},
                line={
                    "index": s.index,
                    "seed": s.seed,
                    **settings,
                    "refine": config.refine,
                    "seconds": round(s.seconds, 4),
                },
            )
            if s.mesh.is_empty:
                empty.append(s)
            elif len(shown) < 8:
                shown.append(s.mesh)
    if preview and shown:
        from md_cli import components
        from mdcore.render.sheets import render_sheet

        backend = components.renderer("auto", device)
        render_sheet(shown, out / "preview.png", backend, views=4, size=160)
    for s in empty:
        click.echo(f"sample {s.index} (seed {s.seed}) came out empty: no surface", err=True)
    seconds = sum(line["seconds"] for line in written.lines) / count
    click.echo(
        f"{count - len(empty)} meshes, {len(empty)} empty, {seconds:.2f} s per sample -> {out}"
    )
