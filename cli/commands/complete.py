"""``md complete``: single-view shape completion with a trained run."""

from __future__ import annotations

import io
import math
from pathlib import Path

import click
import numpy as np

from md_cli.options import (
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
from mdcore.fit.config import ORBIT_ELEVATION_DEG, ORBIT_VIEWS, PRESETS

#: the longest side of a tile of complete.png, in pixels
TILE = 256


@click.command("complete")
@click.argument("run", required=False, type=click.Path(path_type=Path))
@click.option("--out", "-o", required=True, type=click.Path(path_type=Path), help="Output folder.")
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
@component_option("sampler")
@click.option("--steps", default=100, show_default=True, type=click.IntRange(1))
@click.option("--eta", type=click.FloatRange(0, 1), help="DDIM noise (0: deterministic).")
@click.option(
    "--free-last",
    default=0,
    show_default=True,
    type=click.IntRange(0),
    help="Let the known entries move in the last N steps (the paper: 50 of 1000).",
)
@click.option("--batch", default=8, show_default=True, type=click.IntRange(1))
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
@device_option
@precision_option
@mesh_format_option
@refine_option("the unknown offsets")
@cleanup_option
@ema_option
@overwrite_option
def command(
    run,
    out,
    mesh_file,
    view_index,
    size,
    depth,
    camera,
    count,
    seed,
    sampler,
    steps,
    eta,
    free_last,
    batch,
    fit_preset,
    eval_points,
    renderer,
    device,
    precision,
    fmt,
    refine,
    cleanup,
    ema,
    overwrite,
) -> None:
    """Complete N shapes from one view with a trained RUN (a folder md train wrote; without
    RUN, the bundled chair model).

    The view is a depth image: rendered from a mesh (--mesh FILE --view K) or a real one
    (--depth IMAGE --camera CAMERA.json). md fits a grid to that view alone, holds the grid
    vertices the view determines (the seen surface and the free space in front of it) at the
    fit's values, and generates the rest (occluded or outside the image) with the sampler,
    completion i from seed SEED + i.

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

    from md_cli.generated import write_log, write_state
    from mdcore import registry
    from mdcore.diffusion.completion import view_condition
    from mdcore.diffusion.generation import grids_to_meshes
    from mdcore.diffusion.sampling import SampleConfig, sample
    from mdcore.fit.config import fit_config
    from mdcore.fit.one_view import fit_view
    from mdcore.geometry.cleanup import CleanupConfig
    from mdcore.train.checkpoint import load_checkpoint

    check_out_folder(out, "complete.jsonl", overwrite)
    _check_inputs(out, mesh_file, view_index, size, depth, camera, free_last, steps)
    sampler = registry.pick("sampler", sampler, device)
    config = SampleConfig(
        sampler=sampler,
        steps=steps,
        options=(("eta", eta),) if eta is not None else (),
        refine=refine,
        cleanup=CleanupConfig() if cleanup else None,
        precision=precision,
        batch=batch,
        seed=seed,
    )
    checkpoint = load_checkpoint(run_or_bundled(run, ema), device, ema=ema)
    grid, deform_scale = checkpoint.grid, checkpoint.config.deform_scale
    if mesh_file is not None:
        source, view = _mesh_view(mesh_file, view_index or 0, size or 128, renderer, device, out)
        given = {"mesh": str(mesh_file), "view": view_index or 0}
    else:
        from mdcore.fit.one_view import ViewCamera, load_depth

        source, view = None, load_depth(depth, ViewCamera.load(camera))
        given = {"depth": str(depth), "camera": str(camera)}

    fit_settings = fit_config(fit_preset, deform_scale=deform_scale)
    iters = fit_settings.iters_sdf + fit_settings.iters_offsets
    with tqdm(total=iters, desc="fit view", unit="step") as bar:
        fit = fit_view(view, grid, fit_settings, device, renderer=renderer, on_step=bar.update)
    condition = view_condition(grid, view, fit, free_last=free_last)
    extractor = registry.get("extractor", registry.pick("extractor", "auto", device))()
    (one_view,) = grids_to_meshes(
        grid,
        condition.known[None].to(device),
        extractor.extract,
        deform_scale=deform_scale,
        cleanup=config.cleanup,
    )
    one_view = one_view.detach().to("cpu")
    total = -(-count // batch) * steps * (2 if refine else 1)
    with tqdm(total=total, desc="complete", unit="step") as bar:
        completions = sample(
            checkpoint.model,
            grid,
            checkpoint.schedule,
            count,
            config,
            deform_scale=deform_scale,
            device=device,
            condition=condition,
            on_step=bar.update,
        )

    known = condition.mask[:, 0]
    _save_npy(out / "known.npy", known.numpy())
    common = {"run": str(run), **given}
    lines = [
        {
            "name": "one_view",
            "known_vertices": int(known.sum()),
            "vertices": grid.num_verts,
            **write_state(
                out,
                "one_view",
                condition.known,
                one_view,
                fmt,
                checkpoint.config,
                {**common, "fit_preset": fit_preset},
            ),
            **_scores(one_view, source, eval_points),
        }
    ]
    for s in completions:
        name = f"complete_{s.index:04d}"
        settings = {"seed": s.seed, "sampler": sampler, "steps": steps, "free_last": free_last}
        state = write_state(out, name, s.x, s.mesh, fmt, checkpoint.config, common | settings)
        lines.append(
            {
                "name": name,
                "index": s.index,
                "refine": refine,
                "seconds": round(s.seconds, 4),
                **settings,
                **state,
                **_scores(s.mesh, source, eval_points),
            }
        )
    write_log(out / "complete.jsonl", lines)
    _write_sheet(out / "complete.png", view, [one_view] + [s.mesh for s in completions], device)
    _report(lines, mesh_file, out)


def _check_inputs(out, mesh_file, view_index, size, depth, camera, free_last, steps) -> None:
    """Every mistake in the arguments, before the checkpoint loads."""
    if (mesh_file is None) == (depth is None):
        raise MdError("give the view as --mesh FILE (--view K) or as --depth IMAGE --camera JSON")
    if depth is not None and camera is None:
        raise MdError("--depth needs --camera CAMERA.json, the camera that took the image")
    if mesh_file is not None and camera is not None:
        raise MdError("--camera goes with --depth; with --mesh, --view K picks the camera")
    if mesh_file is None and (view_index is not None or size is not None):
        raise MdError("--view and --size go with --mesh; with --depth, camera.json says both")
    if free_last >= steps:
        raise MdError(
            f"--free-last {free_last} frees every one of the {steps} steps; give fewer than "
            "--steps (the paper frees the last 50 of 1000)"
        )


def _mesh_view(mesh_file: Path, view_index: int, size: int, renderer: str, device, out: Path):
    """The normalised mesh and its depth view; writes OUT/camera.json and OUT/depth.npy, so
    ``--depth OUT/depth.npy --camera OUT/camera.json`` takes the same view."""
    from md_cli import components
    from mdcore.atomic import atomic_write_text
    from mdcore.fit.one_view import ViewCamera, render_view
    from mdcore.geometry.mesh_io import load_mesh

    source = load_mesh(mesh_file)
    camera = ViewCamera.orbit(view_index, size=size)
    view = render_view(source.to(device), camera, components.renderer(renderer, device))
    atomic_write_text(out / "camera.json", camera.to_json())
    _save_npy(out / "depth.npy", view.saved_depth())
    return source, view


def _save_npy(path: Path, array: np.ndarray) -> None:
    from mdcore.atomic import atomic_write_bytes

    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    atomic_write_bytes(path, buffer.getvalue())


def _scores(mesh, source, points: int) -> dict[str, float | None]:
    """Chamfer, normal consistency and F-score of ``mesh`` against the source mesh (none
    without one); an empty mesh scores chamfer null."""
    if source is None:
        return {}
    from mdcore.eval.surface_quality import surface_quality

    quality = surface_quality(mesh, source, points=points)
    return {
        "chamfer": quality.chamfer if math.isfinite(quality.chamfer) else None,
        "normal_consistency": quality.normal_consistency,
        "f_score": quality.f_score,
    }


def _write_sheet(path: Path, view, meshes, device) -> None:
    """Rows: the one-view fit, then each completion; columns: the input depth, the mesh from
    the input view, the mesh from the opposite side."""
    import torch

    from md_cli import components
    from mdcore.render.cameras import look_at
    from mdcore.render.png import write_png
    from mdcore.render.sheets import contact_sheet, shaded_render

    camera = view.camera
    height, width = camera.size
    scale = min(1.0, TILE / max(height, width))
    size = (max(1, round(height * scale)), max(1, round(width * scale)))
    both = look_at(
        torch.tensor([camera.eye, camera.opposite().eye], dtype=torch.float32),
        camera.target,
        camera.up,
        fov_deg=camera.fov_deg,
        near=camera.near,
        far=camera.far,
    )
    backend = components.renderer("auto", device)
    shown = _depth_tile(view, size)
    rows = [torch.cat([shown[None], shaded_render(mesh, both, size, backend)]) for mesh in meshes]
    write_png(path, contact_sheet(torch.stack(rows)))


def _depth_tile(view, size: tuple[int, int]):
    """[H, W, 3] the depth image in grey, nearer darker, white where nothing is seen,
    resampled to ``size`` (nearest pixel)."""
    import torch

    height, width = view.camera.size
    rows = ((torch.arange(size[0]) + 0.5) * height / size[0]).long()
    cols = ((torch.arange(size[1]) + 0.5) * width / size[1]).long()
    depth = view.depth.cpu()[rows][:, cols]
    mask = view.mask.cpu()[rows][:, cols]
    seen = view.depth[view.mask]
    near, far = float(seen.min()), float(seen.max())
    grey = 0.15 + 0.6 * (depth - near) / max(far - near, 1e-6)
    return torch.where(mask, grey, 1.0)[..., None].expand(-1, -1, 3)


def _report(lines: list[dict], mesh_file: Path | None, out: Path) -> None:
    fit, completions = lines[0], lines[1:]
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
