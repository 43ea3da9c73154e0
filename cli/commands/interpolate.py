"""``md interpolate``: shapes between two seeds' samples of a trained run."""

from __future__ import annotations

from pathlib import Path

import click

from md_cli.options import (
    SEED,
    ManyValues,
    check_out_folder,
    family_option,
    generating_options,
    out_folder_option,
    sample_config,
    sampling_options,
)
from mdcore.diffusion.guidance import family_fields

LOG = "interpolate.jsonl"
#: the strip's camera: md complete's view 1, a three-quarter view of the normalised shape
STRIP_VIEW = 1
STRIP_TILE = 160


@click.command("interpolate")
@click.argument("run", required=False, type=click.Path(path_type=Path))
@out_folder_option
@click.option(
    "--seeds",
    cls=ManyValues,
    default=(0, 1),
    show_default=True,
    type=SEED,
    help="The two seeds whose md sample shapes are the ends.",
)
@click.option("--frames", default=8, show_default=True, type=int)
@sampling_options()
@family_option
@generating_options
def command(
    run, out, seeds, frames, device, precision, fmt, ema, overwrite, family, **sampling
) -> None:
    """Interpolate between the shapes of two seeds with a trained RUN (a folder md train
    wrote, or an export; without RUN, the bundled chair model): a deterministic sampler (the
    default, DDIM with eta 0) from the spherical interpolation (slerp) of the two seeds'
    starting noises, refined as md sample refines.

    The first and the last frame are md sample's shapes of the two seeds (md sample --seed
    S --n 1, same sampler and steps). Writes OUT/frame_XXXX.<format> and .safetensors,
    OUT/strip.png (every frame from one camera) and OUT/interpolate.jsonl (frame, weight,
    faces, files, seconds). A RUN of several families interpolates within the --family given.

    \b
    Example:
      md interpolate --seeds 1 2 --frames 8 --out lerp
      md interpolate runs/chairs --seeds 1 2 --frames 8 --out lerp
      md interpolate runs/chairs --seeds 3 9 --frames 16 --steps 50 --device cuda -o lerp
    """
    from md_cli.pipelines import open_pipeline
    from mdcore.diffusion.interpolation import frame_weights
    from mdcore.folder_lock import hold
    from mdcore.records.sample_set import SampleSet
    from mdcore.render.sheets import check_tile_count

    check_out_folder(out, LOG, overwrite)
    # strip.png shows every frame: refused before a weight per frame is laid out
    check_tile_count("frames", frames, across=1, size=STRIP_TILE, columns=True, sheet="strip.png")
    frame_weights(seeds, frames)  # before the run loads
    config = sample_config(**sampling)
    pipeline = open_pipeline(run, config, device=device, precision=precision, ema=ema)
    # checks the sampler is deterministic and the family, before any file
    pipeline.interpolate(seeds, frames, family=family)
    with hold(out, "md interpolate"):
        check_out_folder(out, LOG, overwrite)  # again: another md may have written since
        written = SampleSet(
            out, LOG, grid=pipeline.grid, deform_scale=pipeline.deform_scale, fmt=fmt
        )
        empty = _interpolate(written, pipeline, seeds, frames, family, device)
    click.echo(f"{frames} frames ({empty} empty) between seeds {seeds[0]} and {seeds[1]} -> {out}")


def _interpolate(written, pipeline, seeds, frames: int, family, device) -> int:
    """Write the frames as they come, then strip.png; on Ctrl-C, say how many are whole.

    :returns: how many frames came out empty."""
    from tqdm import tqdm

    from md_cli import components
    from md_cli.pipelines import say_how_many_are_whole
    from mdcore.fit.view_camera import ViewCamera
    from mdcore.render.png import write_png
    from mdcore.render.sheets import camera_row

    config, out = pipeline.config, written.out
    with (
        say_how_many_are_whole(
            "md interpolate", written, frames, out, "the same command with --overwrite starts again"
        ),
        tqdm(total=pipeline.total_steps(frames), desc="interpolate", unit="step") as bar,
    ):
        meshes = []
        for frame in pipeline.interpolate(seeds, frames, family=family, on_step=bar.update):
            settings = {"seeds": list(seeds), "weight": frame.weight, "steps": config.steps}
            settings |= family_fields(family, config.guidance)
            line = {
                "frame": frame.index,
                "refine": config.refine,
                "seconds": round(frame.seconds, 4),
            }
            record = {**pipeline.about, **settings}
            written.write(
                f"frame_{frame.index:04d}", frame.x, frame.mesh, record=record, line=line | settings
            )
            meshes.append(frame.mesh)
    camera = ViewCamera.orbit(STRIP_VIEW).cameras()
    backend = components.renderer("auto", device)
    write_png(out / "strip.png", camera_row(meshes, camera, STRIP_TILE, backend))
    return sum(mesh.is_empty for mesh in meshes)
