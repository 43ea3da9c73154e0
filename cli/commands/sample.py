"""``md sample``: a trained run in, mesh files, grid records and a preview out."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import click

from md_cli.options import (
    COMPILE_NOTE,
    SEED,
    check_out_folder,
    family_option,
    generating_options,
    out_folder_option,
    sample_config,
    sampling_options,
)
from mdcore.diffusion.guidance import family_fields
from mdcore.errors import MdError

#: the log of a sample set, one line per sample
LOG = "samples.jsonl"
#: the samples preview.png shows
PREVIEW_MESHES = 8


@click.command("sample")
@click.argument("run", required=False, type=click.Path(path_type=Path))
@out_folder_option
@click.option("--n", "count", default=16, show_default=True, type=click.IntRange(1))
@sampling_options()
@family_option
@click.option("--seed", default=0, show_default=True, type=SEED)
@generating_options
@click.option(
    "--resume", is_flag=True, help="Continue the sample set in --out with the seeds it lacks."
)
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
    run,
    out,
    count,
    seed,
    device,
    precision,
    fmt,
    ema,
    resume,
    preview,
    compile_,
    overwrite,
    family,
    **sampling,
) -> None:
    """Sample N shapes from a trained RUN (a folder md train wrote, or a model.onnx that md
    export wrote); without RUN, from the bundled chair model (docs/model-card.md).

    Writes OUT/sample_XXXX.<format> (one mesh per sample), OUT/sample_XXXX.safetensors (the
    grid state, readable by md extract), OUT/preview.png and OUT/samples.jsonl (seed,
    sampler, steps, faces, seconds per sample), each sample as soon as it is done. Sample i
    starts from seed SEED + i and depends on its seed, sampler and steps alone (not on
    --batch): the same seed gives the same files on the same device. Ctrl-C keeps the
    finished samples; --resume (same SEED, sampler and steps) makes the ones OUT lacks.

    The defaults (auto: DPM-Solver++, 10 steps, no refinement, small parts removed) scored
    within noise of the paper's DDIM 100 + refinement at a twentieth of its network calls
    (docs/generation.md); --sampler ddim --steps 100 --refine --smooth laplacian runs the
    paper's.

    A RUN trained on several families (md train DATA...) samples the --family given, with
    classifier-free guidance --guidance (0: the unconditional model; 1: the family's; more:
    further toward it, at twice the network work), or without --family its unconditional
    model; samples.jsonl records the family and guidance.

    A RUN ending in .onnx is sampled by the torch-free runtime (numpy + onnxruntime on the
    CPU, the model.json beside it read for grid and schedule); with a deterministic sampler
    (the default, or ddim at eta 0) it gives the run's shapes. --precision, --no-ema and
    --compile do not apply to it: the export fixed the first two, and onnxruntime runs it.

    \b
    Example:
      md sample --n 8 --out chairs
      md sample runs/chairs --n 16 --out samples
      md sample runs/chairs --sampler ddim --steps 100 --refine --smooth laplacian -o paper
      md sample runs/chairs --n 64 --sampler ddpm --steps 1000 --batch 32 --device cuda -o s
      md sample runs/chairs --n 512 --batch 16 --device cuda --precision bf16 --compile -o s
      md sample runs/chairs --n 512 --batch 16 --device cuda --resume -o s
      md sample chairs.onnx --n 4 --steps 50 --out samples
      md sample runs/furniture --family table --guidance 2 --n 8 --out tables
    """
    from tqdm import tqdm

    from md_cli.pipelines import open_pipeline, say_how_many_are_whole
    from mdcore.folder_lock import hold
    from mdcore.records.sample_set import SampleSet

    if resume and overwrite:
        raise MdError("--resume continues OUT and --overwrite replaces it; give one of them")
    check_out_folder(out, LOG, overwrite or resume)
    config = sample_config(**sampling)
    pipeline = open_pipeline(
        run, config, device=device, precision=precision, compile=compile_, ema=ema
    )  # a RUN that is not one fails before the bar
    pipeline.check_family(family)
    config = pipeline.config
    settings = {"sampler": config.sampler, "steps": config.steps}
    settings |= family_fields(family, config.guidance)
    with hold(out, "md sample"):
        check_out_folder(out, LOG, overwrite or resume)  # again: another md may have written
        written = SampleSet(
            out, LOG, grid=pipeline.grid, deform_scale=pipeline.deform_scale, fmt=fmt, resume=resume
        )
        seeds = _missing(
            out,
            written.earlier,
            seed,
            count,
            {**settings, "refine": config.refine, "family": family},
        )
        missing = count - sum(seed <= line["seed"] < seed + count for line in written.earlier)
        if compile_ and missing:
            click.echo(COMPILE_NOTE)
        shown, empty = {}, [line for line in written.earlier if line["mesh"] is None]
        with (
            say_how_many_are_whole(
                "md sample", written, count, out, "the same command with --resume makes the rest"
            ),
            tqdm(total=pipeline.total_steps(missing), desc="sample", unit="step") as bar,
        ):
            for s in pipeline.generate(seeds, family=family, on_step=bar.update):
                index = s.seed - seed
                line = written.write(
                    f"sample_{index:04d}",
                    s.x,
                    s.mesh,
                    record={**pipeline.about, "seed": s.seed, **settings},
                    line={
                        "index": index,
                        "seed": s.seed,
                        **settings,
                        "refine": config.refine,
                        "seconds": round(s.seconds, 4),
                    },
                )
                if s.mesh.is_empty:
                    empty.append(line)
                elif len(shown) < PREVIEW_MESHES:
                    shown[index] = s.mesh
        written.close()
        if preview:
            _preview(out, written.earlier, shown, device)
    for line in sorted(empty, key=lambda line: line["index"]):
        click.echo(
            f"sample {line['index']} (seed {line['seed']}) came out empty: no surface", err=True
        )
    total = len(written.earlier) + written.written
    earlier = f" ({len(written.earlier)} from an earlier run)" if written.earlier else ""
    click.echo(
        f"{total - len(empty)} meshes, {len(empty)} empty, "
        f"{written.seconds / max(written.written, 1):.2f} s per sample{earlier} -> {out}"
    )


def _missing(out: Path, earlier: list[dict], seed: int, count: int, settings: dict) -> Iterator:
    """The seeds of SEED .. SEED + N - 1 that OUT's earlier samples lack, as they are taken.

    :raises MdError: an earlier sample was made with other settings or another --seed."""
    for line in earlier:
        other = {key: line.get(key) for key in settings if line.get(key) != settings[key]}
        if other or line.get("seed") != seed + line["index"]:
            made = ", ".join(
                f"{key} {line.get(key)}" for key in (*settings, "seed") if line.get(key) is not None
            )
            raise MdError(
                f"--resume: {out} holds sample {line['index']} of {made}; resume with those "
                "settings and its --seed, or give --overwrite to start again"
            )
    done = {line["seed"] for line in earlier}
    return (s for s in range(seed, seed + count) if s not in done)


def _preview(out: Path, earlier: list[dict], shown: dict, device) -> None:
    """OUT/preview.png: the first samples with a surface, 4 views each, this run's from
    memory and an earlier run's from their files."""
    from md_cli import components
    from mdcore.geometry.mesh_io import load_mesh
    from mdcore.render.sheets import render_sheet

    first = sorted(
        [
            *((line["index"], line["mesh"]) for line in earlier if line["mesh"]),
            *((index, None) for index in shown),
        ]
    )[:PREVIEW_MESHES]
    if not first:
        return
    meshes = [shown.get(i) or load_mesh(out / name, normalize=False) for i, name in first]
    render_sheet(
        meshes, out / "preview.png", components.renderer("auto", device), views=4, size=160
    )
