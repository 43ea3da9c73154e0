"""``md extract``: a grid record back to a mesh file."""

from __future__ import annotations

from pathlib import Path

import click

from md_cli.options import component_option, smooth_option
from mdcore.geometry.cleanup import RECORD_CLEANUP


@click.command("extract")
@click.argument("record", type=click.Path(path_type=Path))
@click.option(
    "--out",
    "--output",
    "-o",
    "output",
    required=True,
    type=click.Path(path_type=Path),
    help="Mesh file to write (.obj, .ply or .glb).",
)
@click.option(
    "--postprocess/--raw",
    default=RECORD_CLEANUP is not None,
    show_default=True,
    help="--postprocess: drop parts under 5% of the largest and smooth as --smooth says; "
    "--raw: the surface as extracted (every clean-up raised fitted records' chamfer, "
    "docs/generation.md).",
)
@smooth_option("none")
@component_option("extractor")
def command(record: Path, output: Path, postprocess: bool, smooth: str, extractor: str) -> None:
    """Turn a grid RECORD (.safetensors from md fit or md sample) into a mesh file.

    \b
    Example:
      md extract grids/chair_0000.safetensors -o chair.obj
      md extract grids/chair_0000.safetensors -o chair_clean.ply --postprocess
      md extract grids/chair_0000.safetensors -o chair_smooth.obj --postprocess --smooth taubin
    """
    import torch

    from md_cli import components
    from mdcore.geometry.cleanup import CLEANUPS
    from mdcore.geometry.mesh_io import check_mesh_output, save_mesh
    from mdcore.records.record import load_record, record_to_mesh

    check_mesh_output(output)  # before extracting, which takes long at large R
    cleanup = CLEANUPS[smooth] if postprocess else None
    backend = components.extractor(extractor, torch.device("cpu"))
    mesh = record_to_mesh(load_record(record), backend, cleanup=cleanup)
    save_mesh(mesh, output)
    click.echo(f"{output}: {mesh.num_verts} vertices, {mesh.num_faces} faces")
