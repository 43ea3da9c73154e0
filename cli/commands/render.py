"""``md render``: a contact-sheet PNG of meshes, one row of shaded views per mesh."""

from __future__ import annotations

from pathlib import Path

import click

from md_cli.options import component_option, device_option


@click.command("render")
@click.argument("meshes", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--out",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="PNG file to write.",
)
@click.option(
    "--views",
    default=8,
    show_default=True,
    type=click.IntRange(1, 64),
    help="Shaded views per mesh (a turntable at 20 degrees elevation).",
)
@click.option(
    "--size",
    default=256,
    show_default=True,
    type=click.IntRange(16, 4096),
    help="Pixels per view (square).",
)
@component_option("renderer")
@device_option
def command(
    meshes: tuple[Path, ...], out: Path, views: int, size: int, renderer: str, device
) -> None:
    """Render MESH files into a contact sheet: one row per mesh, VIEWS shaded views each.

    Meshes are normalised on loading and framed to fill each view.

    \b
    Example:
      md render chairs/chair_0000.obj chairs/chair_0001.obj -o chairs.png --views 6
    """
    from md_cli import components
    from mdcore.geometry.mesh_io import load_mesh
    from mdcore.render.sheets import check_sheet_size, render_sheet

    check_sheet_size(len(meshes), views, size)  # before any mesh is loaded
    backend = components.renderer(renderer, device)
    loaded = [load_mesh(path, normalize=True) for path in meshes]
    render_sheet(loaded, out, backend, views=views, size=size, progress=True)
    click.echo(f"wrote {out} ({len(loaded)} mesh(es) x {views} views, {size} px)")
