"""``md fit``: meshes in, a dataset of grid records out."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import click
from tqdm import tqdm

from md_cli import components
from md_cli.options import component_option, device_option, fit_settings_option
from md_cli.progress import shape_bar
from mdcore import registry
from mdcore.atomic import ensure_folder
from mdcore.fit.config import PRESETS, fit_config

if TYPE_CHECKING:
    from mdcore.fit.dataset import FitSummary, Shard


def _default_shard() -> str:
    """Under torchrun each process takes its own share."""
    return f"{os.environ.get('RANK', '0')}/{os.environ.get('WORLD_SIZE', '1')}"


@click.command("fit")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", "-o", required=True, type=click.Path(path_type=Path), help="Dataset folder.")
@component_option("grid")
@click.option(
    "--res",
    default="64",
    show_default=True,
    help="Grid resolution or preset (bcc: an even R from 4 to 256; memory grows as R^3).",
)
@click.option("--preset", type=click.Choice(sorted(PRESETS)), default="default", show_default=True)
@component_option("renderer")
@component_option("extractor")
@device_option
@click.option(
    "--batch", default=1, show_default=True, type=click.IntRange(1), help="Shapes at once."
)
@click.option("--iters", type=click.IntRange(2), help="Steps of both passes together.")
@click.option("--init", type=click.Choice(["winding", "random"]), help="SDF initialisation.")
@fit_settings_option
@click.option("--shard", default=None, help="i/n: take every n-th shape from the i-th.")
@click.option("--preview/--no-preview", default=True, help="Write preview.png of a few shapes.")
def command(
    inputs,
    out,
    grid,
    res,
    preset,
    renderer,
    extractor,
    device,
    batch,
    iters,
    init,
    settings,
    shard,
    preview,
) -> None:
    """Fit a tet grid to each mesh in INPUTS (files or folders, searched recursively).

    Writes one .safetensors record per shape and manifest.jsonl to --out. A rerun skips
    shapes already done (their record and mesh unchanged, by sha256); a bad mesh is recorded
    as failed and the run goes on; the exit code is 1 if any shape failed, 130 on Ctrl-C
    (every record written so far is kept: rerun to resume). See docs/reliability.md.

    \b
    Example:
      md shapes --family chair --n 20 --out chairs
      md fit chairs --out chair-grids --res 32 --batch 4
      md fit chairs --out chair-grids --set w_normal=2 --set sdf_reg=0.1,0.005
      md fit shapenet/03001627 --out grids --device cuda --batch 16 --shard 0/4
    """
    # imported here: torch and trimesh, which md --help need not wait for
    from mdcore.fit.dataset import FitInterrupted, FitStopped, Shard, check_same_grid, find_sources
    from mdcore.fit.fitter import Fitter
    from mdcore.render.sheets import check_view_size

    config = fit_config(preset, iters=iters, **{"init": init, **settings})
    check_view_size("image_size", config.image_size)  # the views it renders, before any fit
    take = Shard.parse(shard or _default_shard())
    sources = find_sources(inputs)
    grid_name = registry.pick("grid", grid, device)
    tet_grid = registry.get("grid", grid_name)(resolution=int(res) if res.isdigit() else res)
    ensure_folder(out)  # a file or an unwritable folder fails now, not after the first fit
    fitter = Fitter(
        tet_grid,
        components.extractor(extractor, device),
        components.renderer(renderer, device),
        config,
        device,
    )
    check_same_grid(out, fitter)  # before the progress bar starts
    try:
        summary = _fit(sources, out, fitter, batch, take)
    except FitInterrupted as stop:
        _report(stop.summary, out)
        click.echo(
            "md fit: interrupted; the records listed ok in manifest.jsonl are whole, "
            "rerun the same command to resume",
            err=True,
        )
        raise SystemExit(130) from None
    except FitStopped as stop:
        _report(stop.summary, out)
        raise
    _report(summary, out)
    if preview and summary.fitted_records:
        from mdcore.fit.dataset import write_fit_preview

        write_fit_preview(summary.fitted_records[:4], out / "preview.png", fitter)
    if summary.failed:
        raise SystemExit(1)


def _fit(sources, out: Path, fitter, batch: int, take: Shard) -> FitSummary:
    from mdcore.fit.dataset import fit_dataset

    with shape_bar(len(take.select(sources)), "fit") as bar:

        def show(summary):
            bar.set_postfix(
                ok=summary.done,
                failed=len(summary.failed),
                median_chamfer=f"{summary.median_chamfer:.2e}",
            )

        return fit_dataset(
            sources,
            out,
            fitter,
            batch=batch,
            shard=take,
            on_shape=show,
            on_progress=bar.update,
            on_note=lambda text: tqdm.write(f"md: {text}", file=sys.stderr),
        )


def _report(summary: FitSummary, out: Path) -> None:
    click.echo(
        f"{summary.done} fitted, {summary.skipped} already done, {len(summary.failed)} failed; "
        f"median chamfer {summary.median_chamfer:.3e}; "
        f"{summary.seconds / max(1, summary.done):.1f} s per shape -> {out}"
    )
    for source, error in summary.failed:
        click.echo(f"failed: {source}: {error}", err=True)
