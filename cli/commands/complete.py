"""``md complete``: single-view shape completion with a trained run."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from md_cli.options import (
    SEED,
    check_out_folder,
    component_option,
    family_option,
    generating_options,
    out_folder_option,
    sample_config,
    sampling_options,
)
from mdcore.diffusion.config import SampleConfig
from mdcore.errors import MdError
from mdcore.fit.config import ORBIT_ELEVATION_DEG, ORBIT_VIEWS, PRESETS

LOG = "complete.jsonl"
#: md complete's sampling: DDIM 100 with refinement, as before md sample's few-step default
#: (replacement conditioning was not part of that sweep, docs/generation.md)
COMPLETION = SampleConfig(sampler="ddim", steps=100, refine=True)
RERUN = "the same command with --overwrite starts again"


@click.command("complete")
@click.argument("run", required=False, type=click.Path(path_type=Path))
@out_folder_option
@click.option(
    "--mesh",
    "mesh_file",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Take the view of this mesh (normalised as md fit does) and score against it.",
)
@click.option(
    "--view",
    "view_index",
    type=click.IntRange(0, ORBIT_VIEWS - 1),
    help=f"With --mesh: view K of {ORBIT_VIEWS} around the shape, {ORBIT_ELEVATION_DEG:g} "
    "degrees up, 0 from +z [default: 0].",
)
@click.option(
    "--size", type=click.IntRange(8), help="With --mesh: the view's pixels [default: 128]."
)
@click.option(
    "--depth",
    type=click.Path(dir_okay=False, path_type=Path),
    help="A depth image: .npy in world units or a grey .png in depth_unit steps, 0: no surface.",
)
@click.option(
    "--camera",
    type=click.Path(dir_okay=False, path_type=Path),
    help="The camera.json of --depth (docs/generation.md).",
)
@click.option("--n", "count", default=4, show_default=True, type=click.IntRange(1))
@click.option("--seed", default=0, show_default=True, type=SEED)
@sampling_options("the unknown offsets", COMPLETION)
@family_option
@click.option(
    "--free-last",
    default=0,
    show_default=True,
    type=int,
    help="Let the known entries move in the last N steps (the paper: 50 of 1000).",
)
@click.option(
    "--fit-preset",
    type=click.Choice(sorted(PRESETS)),
    default="default",
    show_default=True,
    help="How the one view is fitted (md fit's presets).",
)
@click.option(
    "--eval-points",
    default=30_000,
    show_default=True,
    type=click.IntRange(100),
    help="With --mesh: samples per surface for the scores against it.",
)
@component_option("renderer")
@generating_options
def command(
    run, out, mesh_file, view_index, size, depth, camera, count, seed, free_last, fit_preset,
    eval_points, renderer, device, precision, fmt, ema, overwrite, family, **sampling
) -> None:  # fmt: skip
    """Complete N shapes from one view with a trained RUN (a folder md train wrote, or an
    export; without RUN, the bundled chair model).

    The view is a depth image: rendered from a mesh (--mesh FILE --view K) or a real one
    (--depth IMAGE --camera CAMERA.json). md fits a grid to that view alone, holds the grid
    vertices the view determines (the seen surface and the free space in front of it) at the
    fit's values, and generates the rest (occluded or outside the image) with the sampler,
    completion i from seed SEED + i. A RUN of several families completes the view as the
    --family given.

    Writes OUT/complete_XXXX.<format> and .safetensors (the completions), OUT/one_view.*
    (the one-view fit), OUT/known.npy (the held vertices), OUT/complete.png (the input view,
    then the fit and each completion from the input view and from the opposite side) and
    OUT/complete.jsonl; with --mesh also OUT/camera.json and OUT/depth.npy (the view, which
    --depth and --camera take back) and, in complete.jsonl, each result's chamfer, normal
    consistency and F-score against the mesh.

    \b
    Example:
      md complete --mesh chairs/chair_0007.obj --view 1 --n 4 --out done
      md complete runs/chairs --mesh chairs/chair_0007.obj --view 1 --n 4 --out done
      md complete runs/chairs --depth done/depth.npy --camera done/camera.json --out again
      md complete runs/chairs --depth scan.png --camera scan.json --free-last 5 --out scan
    """
    from tqdm import tqdm

    from md_cli import components
    from md_cli.pipelines import open_pipeline, say_how_many_are_whole
    from mdcore.diffusion.completion import complete, fit_to_view, take_view
    from mdcore.diffusion.loop import check_free_last
    from mdcore.fit.config import fit_config
    from mdcore.folder_lock import hold
    from mdcore.records.sample_set import SampleSet
    from mdcore.render.completion_sheet import TILE, completion_sheet
    from mdcore.render.png import write_png
    from mdcore.render.sheets import check_tile_count, check_view_size

    check_out_folder(out, LOG, overwrite)
    _check_inputs(mesh_file, view_index, size, depth, camera)
    check_view_size("size", size or 128)  # the sizes asked for, before anything is allocated
    check_tile_count("count", count, across=3, size=TILE, extra=1, sheet="complete.png")
    config = sample_config(**sampling)
    check_free_last(free_last, config.steps)  # before the run loads
    pipeline = open_pipeline(run, config, device=device, precision=precision, ema=ema)
    pipeline.check_family(family)
    with hold(out, "md complete"):
        check_out_folder(out, LOG, overwrite)  # again: another md may have written since
        backend = components.renderer(renderer, device)
        source, view, given = take_view(
            out,
            backend,
            device,
            mesh=mesh_file,
            view=view_index or 0,
            size=size or 128,
            depth=depth,
            camera=camera,
        )
        fit_settings = fit_config(fit_preset)
        with tqdm(total=fit_settings.iters, desc="fit view", unit="step") as bar:
            fitted = fit_to_view(
                pipeline,
                view,
                fit_settings,
                extractor=components.extractor("auto", device),
                renderer=backend,
                device=device,
                free_last=free_last,
                on_step=bar.update,
            )
        written = SampleSet(
            out, LOG, grid=pipeline.grid, deform_scale=pipeline.deform_scale, fmt=fmt
        )
        with (
            say_how_many_are_whole("md complete", written, count + 1, out, RERUN),
            tqdm(total=pipeline.total_steps(count), desc="complete", unit="step") as bar,
        ):
            done = complete(
                pipeline,
                fitted,
                range(seed, seed + count),
                written,
                about={**pipeline.about, **given},
                fit_about={"fit_preset": fit_preset},
                source=source,
                eval_points=eval_points,
                family=family,
                on_step=bar.update,
            )
        write_png(out / "complete.png", completion_sheet(view, done.meshes, backend))
        _report(done.fit, done.completions, mesh_file, out)


def _check_inputs(mesh_file, view_index, size, depth, camera) -> None:
    """Every mistake in how the view is given, before the run loads."""
    if (mesh_file is None) == (depth is None):
        raise MdError("give the view as --mesh FILE (--view K) or as --depth IMAGE --camera JSON")
    if depth is not None and camera is None:
        raise MdError("--depth needs --camera CAMERA.json, the camera that took the image")
    if mesh_file is not None and camera is not None:
        raise MdError("--camera goes with --depth; with --mesh, --view K picks the camera")
    if mesh_file is None and (view_index is not None or size is not None):
        raise MdError("--view and --size go with --mesh; with --depth, camera.json says both")


def _report(fit: dict, completions: list[dict], mesh_file: Path | None, out: Path) -> None:
    empty = [line for line in completions if line["mesh"] is None]
    for line in empty:
        click.echo(f"{line['name']} (seed {line['seed']}) came out empty: no surface", err=True)
    click.echo(
        f"{len(completions) - len(empty)} completions, {len(empty)} empty; "
        f"{fit['known_vertices']} of {fit['vertices']} vertices known -> {out}"
    )
    if mesh_file is None:
        return
    scored = [line["chamfer"] for line in completions if line["chamfer"] is not None]
    fitted = "empty" if fit["chamfer"] is None else f"{fit['chamfer']:.3e}"
    done = f"mean {np.mean(scored):.3e}, best {min(scored):.3e}" if scored else "all empty"
    click.echo(f"chamfer to {mesh_file}: one-view fit {fitted}; completions {done}")
