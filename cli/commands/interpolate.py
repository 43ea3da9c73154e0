"""``md interpolate``: shapes between two seeds' samples of a trained run."""

from __future__ import annotations

from pathlib import Path

import click

from md_cli.options import (
    SEED,
    ManyValues,
    check_out_folder,
    cleanup_option,
    device_option,
    ema_option,
    mesh_format_option,
    overwrite_option,
    precision_option,
    refine_option,
    run_or_bundled,
)
from mdcore.errors import MdError

#: the strip's camera: md complete's view 1, a three-quarter view of the normalised shape
STRIP_VIEW = 1
STRIP_TILE = 160


@click.command("interpolate")
@click.argument("run", required=False, type=click.Path(path_type=Path))
@click.option("--out", "-o", required=True, type=click.Path(path_type=Path), help="Output folder.")
@click.option(
    "--seeds",
    cls=ManyValues,
    default=(0, 1),
    show_default=True,
    type=SEED,
    help="The two seeds whose md sample shapes are the ends.",
)
@click.option("--frames", default=8, show_default=True, type=click.IntRange(2))
@click.option("--steps", default=100, show_default=True, type=click.IntRange(1))
@device_option
@precision_option
@mesh_format_option
@refine_option()
@cleanup_option
@ema_option
@overwrite_option
def command(
    run, out, seeds, frames, steps, device, precision, fmt, refine, cleanup, ema, overwrite
) -> None:
    """Interpolate between the shapes of two seeds with a trained RUN (a folder md train
    wrote; without RUN, the bundled chair model): DDIM with eta 0 from the spherical
    interpolation (slerp) of the two seeds' starting noises, refined as md sample refines.

    The first and the last frame are md sample's shapes of the two seeds (md sample --seed
    S --n 1 --sampler ddim --eta 0, same steps). Writes OUT/frame_XXXX.<format> and
    .safetensors, OUT/strip.png (every frame from one camera) and OUT/interpolate.jsonl
    (frame, weight, faces, files, seconds).

    \b
    Example:
      md interpolate --seeds 1 2 --frames 8 --out lerp
      md interpolate runs/chairs --seeds 1 2 --frames 8 --out lerp
      md interpolate runs/chairs --seeds 3 9 --frames 16 --steps 50 --device cuda -o lerp
    """
    from tqdm import tqdm

    from md_cli.generated import write_log, write_state
    from mdcore.diffusion.interpolation import interpolate
    from mdcore.diffusion.sampling import SampleConfig
    from mdcore.geometry.cleanup import CleanupConfig
    from mdcore.train.checkpoint import load_checkpoint

    check_out_folder(out, "interpolate.jsonl", overwrite)
    if len(seeds) != 2:
        given = " ".join(map(str, seeds))
        raise MdError(f"--seeds {given}: give two seeds, the ends, e.g. --seeds 1 2")
    if seeds[0] == seeds[1]:
        raise MdError(f"--seeds {seeds[0]} {seeds[1]}: give two different seeds")
    config = SampleConfig(
        sampler="ddim",
        steps=steps,
        refine=refine,
        cleanup=CleanupConfig() if cleanup else None,
        precision=precision,
    )
    checkpoint = load_checkpoint(run_or_bundled(run, ema), device, ema=ema)
    with tqdm(total=frames * steps * (2 if refine else 1), desc="interpolate", unit="step") as bar:
        result = interpolate(
            checkpoint.model,
            checkpoint.grid,
            checkpoint.schedule,
            seeds,
            frames,
            config,
            deform_scale=checkpoint.config.deform_scale,
            device=device,
            on_step=bar.update,
        )
    lines = []
    for frame in result:
        settings = {"seeds": list(seeds), "weight": frame.weight, "steps": steps}
        state = write_state(
            out,
            f"frame_{frame.index:04d}",
            frame.x,
            frame.mesh,
            fmt,
            checkpoint.config,
            {"run": str(run), **settings},
        )
        line = {"frame": frame.index, "refine": refine, "seconds": round(frame.seconds, 4)}
        lines.append(line | settings | state)
    write_log(out / "interpolate.jsonl", lines)
    _write_strip(out / "strip.png", [frame.mesh for frame in result], device)
    empty = sum(frame.mesh.is_empty for frame in result)
    click.echo(f"{frames} frames ({empty} empty) between seeds {seeds[0]} and {seeds[1]} -> {out}")


def _write_strip(path: Path, meshes, device) -> None:
    """One row: every frame from the same camera, so the shapes are comparable."""
    import torch

    from md_cli import components
    from mdcore.fit.one_view import ViewCamera
    from mdcore.render.png import write_png
    from mdcore.render.sheets import contact_sheet, shaded_render

    camera = ViewCamera.orbit(STRIP_VIEW).cameras()
    backend = components.renderer("auto", device)
    tiles = [shaded_render(mesh, camera, STRIP_TILE, backend)[0] for mesh in meshes]
    write_png(path, contact_sheet(torch.stack(tiles)[None]))
