"""``md demo``: the pipeline end to end on a few procedural shapes, on this machine."""

from __future__ import annotations

import time
from pathlib import Path

import click

from md_cli.options import device_option
from md_cli.progress import shape_bar
from mdcore import registry
from mdcore.fit.config import fit_config
from mdcore.fit.dataset import find_sources, fit_dataset, write_fit_preview
from mdcore.fit.fitter import make_fitter
from mdcore.geometry.cleanup import CleanupConfig
from mdcore.geometry.mesh_io import save_mesh
from mdcore.geometry.procedural import make_instance
from mdcore.records.record import load_record, record_to_mesh


@click.command("demo")
@click.option("--out", "-o", default="demo-out", show_default=True, type=click.Path(path_type=Path))
@click.option("--family", default="chair", show_default=True)
@click.option("--n", "count", default=4, show_default=True, type=click.IntRange(1))
@click.option("--res", default=32, show_default=True, type=int)
@device_option
def command(out: Path, family: str, count: int, res: int, device) -> None:
    """Make N procedural shapes, fit a tet grid to each, extract and preview them.

    Writes OUT/shapes (source meshes), OUT/grids (records + manifest), OUT/meshes (extracted,
    cleaned meshes) and OUT/preview.png (each source above its fitted grid's mesh).

    \b
    Example:
      md demo --out demo-out
      md demo --family mug --n 2 --res 48
    """
    began = time.perf_counter()
    run_device = device
    shapes = out / "shapes"
    for index in range(count):
        mesh, _ = make_instance(family, 0, index)
        save_mesh(mesh, shapes / f"{family}_{index:04d}.obj")
    click.echo(f"1/3 wrote {count} {family} meshes to {shapes}")

    grid = registry.get("grid", registry.pick("grid", "auto", device))(resolution=res)
    fitter = make_fitter(grid, fit_config("fast"), run_device)
    with shape_bar(count, "fit") as bar:
        summary = fit_dataset(find_sources([shapes]), out / "grids", fitter, on_progress=bar.update)
    click.echo(
        f"2/3 fitted {summary.done} grids ({grid.key}, median chamfer "
        f"{summary.median_chamfer:.2e}) in {out / 'grids'}"
    )

    records = sorted((out / "grids").glob("*.safetensors"))
    for record_path in records:
        mesh = record_to_mesh(load_record(record_path), cleanup=CleanupConfig())
        save_mesh(mesh, out / "meshes" / f"{record_path.stem}.obj")
    write_fit_preview(records[:4], out / "preview.png", device=run_device)
    click.echo(
        f"3/3 extracted {len(records)} meshes to {out / 'meshes'}, preview {out / 'preview.png'}"
    )
    click.echo(f"demo done in {time.perf_counter() - began:.0f} s")
