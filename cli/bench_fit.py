"""``md bench fit``: seconds per shape and median chamfer of fitting procedural shapes."""

from __future__ import annotations

import statistics
import time

import click
import torch

from md_cli.devices import pick_device, pick_extractor, pick_renderer
from md_cli.options import ManyValues
from mdcore import registry
from mdcore.fit import PRESETS, Fitter, fit_config, make_target
from mdcore.mesh import Mesh
from mdcore.shapes import make_instance


def procedural_meshes(family: str, n: int, seed: int) -> list[Mesh]:
    return [Mesh.from_trimesh(make_instance(family, seed, i)[0]) for i in range(n)]


@click.command("fit")
@click.option("--res", cls=ManyValues, type=int, default=(32,), show_default=True)
@click.option("--n", "count", default=8, show_default=True, type=click.IntRange(1))
@click.option("--batch", cls=ManyValues, type=click.IntRange(1), default=(1,), show_default=True)
@click.option("--family", default="chair", show_default=True)
@click.option("--preset", type=click.Choice(sorted(PRESETS)), default="default", show_default=True)
@click.option("--device", default="auto", show_default=True)
@click.option("--renderer", default="auto", show_default=True)
@click.option("--extractor", default="auto", show_default=True)
@click.option("--seed", default=0, show_default=True)
def command(res, count, batch, family, preset, device, renderer, extractor, seed) -> None:
    """Fit N procedural shapes per setting; print seconds per shape and median chamfer.

    \b
    Example:
      md bench fit --res 32 64 --n 8
      md bench fit --res 64 --n 32 --batch 1 16 --device cuda
    """
    run_device = pick_device(device)
    meshes = procedural_meshes(family, count, seed)
    config = fit_config(preset)
    rows = []
    for r in res:
        grid = registry.get("grid", "bcc")(resolution=r)
        fitter = Fitter(
            grid,
            registry.get("extractor", pick_extractor(extractor, run_device))(),
            registry.get("renderer", pick_renderer(renderer, run_device))(device=run_device),
            config,
            run_device,
        )
        for b in batch:
            chamfers, unfitted = [], []
            began = time.perf_counter()
            for start in range(0, count, b):
                targets = [make_target(m, config, run_device) for m in meshes[start : start + b]]
                for result in fitter.fit(targets):
                    chamfers.append(result.chamfer)
                    unfitted.append(result.chamfer_unfitted)
            if run_device.type == "cuda":
                torch.cuda.synchronize(run_device)
            seconds = (time.perf_counter() - began) / count
            rows.append(
                (
                    grid.key,
                    b,
                    str(run_device),
                    seconds,
                    1 / seconds,
                    statistics.median(chamfers),
                    statistics.median(unfitted),
                )
            )
    click.echo(
        f"{'grid':<8} {'batch':>5} {'device':<7} {'s/shape':>8} {'shapes/s':>8} "
        f"{'chamfer':>10} {'unfitted':>10} {'ratio':>6}"
    )
    for key, b, dev, sec, rate, cd, cd0 in rows:
        click.echo(
            f"{key:<8} {b:>5} {dev:<7} {sec:>8.3f} {rate:>8.3f} {cd:>10.3e} {cd0:>10.3e} "
            f"{cd / cd0:>6.2f}"
        )
