"""``md bench fit``: seconds per shape and the quality of fitting procedural shapes: median
chamfer, normal consistency and F-score against the source meshes, per fit length."""

from __future__ import annotations

import functools
import statistics
import time

import click

from md_cli import components
from md_cli.bench.table import sync, text_table
from md_cli.options import ManyValues, component_option, device_option, fit_settings_option
from md_cli.progress import shape_bar
from mdcore import registry
from mdcore.eval.surface_quality import surface_quality
from mdcore.fit.config import PRESETS, FitConfig, fit_config
from mdcore.fit.fitter import Fitter
from mdcore.fit.targets import make_target
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.procedural import make_instance


def procedural_meshes(family: str, n: int, seed: int) -> list[Mesh]:
    make = registry.get("shape", family)
    return [Mesh.from_trimesh(make_instance(family, make, seed, i)[0]) for i in range(n)]


def _fit_all(fitter, meshes, config: FitConfig, batch: int, device, bar, points: int):
    """Fit ``meshes`` in batches: (seconds per shape, [chamfer], [unfitted], [quality])."""
    steps = config.iters
    chamfers, unfitted, qualities = [], [], []
    seconds = 0.0
    for start in range(0, len(meshes), batch):
        chunk = meshes[start : start + batch]
        began = time.perf_counter()
        targets = [make_target(m, config, device) for m in chunk]
        on_step = functools.partial(bar.update, len(chunk) / steps)
        results = fitter.fit(targets, on_step=on_step)
        sync(device)
        seconds += time.perf_counter() - began  # the quality look-ups below are not timed
        for target, result in zip(targets, results, strict=True):
            chamfers.append(result.chamfer)
            unfitted.append(result.chamfer_unfitted)
            (mesh,) = fitter.extract(result.sdf[None], result.deform[None])
            qualities.append(surface_quality(mesh, target.mesh, points=points))
    return seconds / len(meshes), chamfers, unfitted, qualities


@click.command("fit")
@click.option("--res", cls=ManyValues, type=int, default=(32,), show_default=True)
@click.option("--n", "count", default=8, show_default=True, type=click.IntRange(1))
@click.option("--batch", cls=ManyValues, type=click.IntRange(1), default=(1,), show_default=True)
@click.option(
    "--iters",
    cls=ManyValues,
    type=click.IntRange(2),
    help="fit lengths (both passes, split as the preset): one row each [default: the preset's]",
)
@click.option("--family", default="chair", show_default=True)
@click.option("--preset", type=click.Choice(sorted(PRESETS)), default="default", show_default=True)
@click.option(
    "--init",
    type=click.Choice(["winding", "random"]),
    help="SDF initialisation [default: the preset's]",
)
@fit_settings_option
@click.option(
    "--points",
    default=30_000,
    show_default=True,
    type=click.IntRange(1),
    help="samples per surface for NC, F",
)
@component_option("grid")
@device_option
@component_option("renderer")
@component_option("extractor")
@click.option("--seed", default=0, show_default=True)
def command(
    res,
    count,
    batch,
    iters,
    family,
    preset,
    init,
    settings,
    points,
    grid,
    device,
    renderer,
    extractor,
    seed,
) -> None:
    """Fit N procedural shapes per setting; print seconds per shape and the fit quality.

    Each grid first runs a short warm-up fit (caches, kernel compilation), then every batch
    size and fit length fits the same N shapes; s/shape is the wall time over N, CUDA
    synchronised. chamfer is the median chamfer to the source, unfitted the median with
    offsets at zero, ratio their quotient; NC (normal consistency) and F (F-score at 1% of
    the bounding-box diagonal) are medians of mdcore.eval.surface_quality on --points
    samples. Several --iters values show how the fit converges.

    \b
    Example:
      md bench fit --res 32 64 --n 8
      md bench fit --res 32 --n 3 --batch 3 --iters 80 160 320 640
      md bench fit --res 16 --n 2 --batch 2 --init random --iters 160 640
      md bench fit --res 32 --n 3 --batch 3 --set sdf_reg=0.1,0.005
      md bench fit --res 64 --n 32 --batch 1 16 --device cuda
    """
    overrides = {"init": init, **settings}
    fit_config(preset, **overrides)  # a bad setting fails before the shapes are made
    grid_name = registry.pick("grid", grid, device)
    meshes = procedural_meshes(family, count, seed)
    lengths = iters or (None,)
    header = ("grid", "batch", "iters", "device", "s/shape", "shapes/s", "chamfer", "unfitted")
    lines = [(*header, "ratio", "NC", "F@1%")]
    backends = (components.extractor(extractor, device), components.renderer(renderer, device))
    with shape_bar(len(res) * len(batch) * len(lengths) * count, "bench fit") as bar:
        for r in res:
            tet_grid = registry.get("grid", grid_name)(resolution=r)
            warm = fit_config(preset, **{**overrides, "iters_sdf": 2, "iters_offsets": 2})
            Fitter(tet_grid, *backends, warm, device).fit([make_target(meshes[0], warm, device)])
            for length in lengths:
                config = fit_config(preset, iters=length, **overrides)
                fitter = Fitter(tet_grid, *backends, config, device)
                for b in batch:
                    seconds, cds, cd0s, quality = _fit_all(
                        fitter, meshes, config, b, device, bar, points
                    )
                    cd, cd0 = statistics.median(cds), statistics.median(cd0s)
                    nc = statistics.median(q.normal_consistency for q in quality)
                    f = statistics.median(q.f_score for q in quality)
                    total = config.iters
                    lines.append(
                        (
                            tet_grid.key,
                            str(b),
                            f"{config.iters_sdf}+{config.iters_offsets}={total}",
                            str(device),
                            f"{seconds:.3f}",
                            f"{1 / seconds:.3f}",
                            f"{cd:.3e}",
                            f"{cd0:.3e}",
                            f"{cd / cd0:.2f}",
                            f"{nc:.3f}",
                            f"{f:.3f}",
                        )
                    )
    click.echo(text_table(lines))
