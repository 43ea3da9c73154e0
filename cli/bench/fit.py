"""``md bench fit``: seconds per shape and median chamfer of fitting procedural shapes."""

from __future__ import annotations

import functools
import statistics
import time

import click

from md_cli.bench.table import sync, text_table
from md_cli.options import ManyValues, component_option, device_option
from md_cli.progress import shape_bar
from mdcore import registry
from mdcore.fit.config import PRESETS, fit_config
from mdcore.fit.fitter import make_fitter, make_target
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.procedural import make_instance


def procedural_meshes(family: str, n: int, seed: int) -> list[Mesh]:
    return [Mesh.from_trimesh(make_instance(family, seed, i)[0]) for i in range(n)]


@click.command("fit")
@click.option("--res", cls=ManyValues, type=int, default=(32,), show_default=True)
@click.option("--n", "count", default=8, show_default=True, type=click.IntRange(1))
@click.option("--batch", cls=ManyValues, type=click.IntRange(1), default=(1,), show_default=True)
@click.option("--family", default="chair", show_default=True)
@click.option("--preset", type=click.Choice(sorted(PRESETS)), default="default", show_default=True)
@component_option("grid")
@device_option
@component_option("renderer")
@component_option("extractor")
@click.option("--seed", default=0, show_default=True)
def command(res, count, batch, family, preset, grid, device, renderer, extractor, seed) -> None:
    """Fit N procedural shapes per setting; print seconds per shape and median chamfer.

    Each grid first runs a short warm-up fit (caches, kernel compilation), then every
    batch size fits the same N shapes; s/shape is the wall time over N, CUDA synchronised.
    ratio is the median chamfer over the median chamfer with offsets at zero.

    \b
    Example:
      md bench fit --res 32 64 --n 8
      md bench fit --res 64 --n 32 --batch 1 16 --device cuda
    """
    run_device = device
    grid_name = registry.pick("grid", grid, device)
    meshes = procedural_meshes(family, count, seed)
    config = fit_config(preset)
    steps = config.iters_sdf + config.iters_offsets
    lines = [("grid", "batch", "device", "s/shape", "shapes/s", "chamfer", "unfitted", "ratio")]
    with shape_bar(len(res) * len(batch) * count, "bench fit") as bar:
        for r in res:
            tet_grid = registry.get("grid", grid_name)(resolution=r)
            warm = fit_config(preset, iters_sdf=2, iters_offsets=2)
            make_fitter(tet_grid, warm, run_device, renderer, extractor).fit(
                [make_target(meshes[0], warm, run_device)]
            )
            fitter = make_fitter(tet_grid, config, run_device, renderer, extractor)
            for b in batch:
                chamfers, unfitted = [], []
                began = time.perf_counter()
                for start in range(0, count, b):
                    chunk = meshes[start : start + b]
                    targets = [make_target(m, config, run_device) for m in chunk]
                    on_step = functools.partial(bar.update, len(chunk) / steps)
                    for result in fitter.fit(targets, on_step=on_step):
                        chamfers.append(result.chamfer)
                        unfitted.append(result.chamfer_unfitted)
                sync(run_device)
                seconds = (time.perf_counter() - began) / count
                cd, cd0 = statistics.median(chamfers), statistics.median(unfitted)
                lines.append(
                    (
                        tet_grid.key,
                        str(b),
                        str(run_device),
                        f"{seconds:.3f}",
                        f"{1 / seconds:.3f}",
                        f"{cd:.3e}",
                        f"{cd0:.3e}",
                        f"{cd / cd0:.2f}",
                    )
                )
    click.echo(text_table(lines))
