"""``md render``: a contact-sheet PNG of meshes, one row of shaded views per mesh."""

from __future__ import annotations

from pathlib import Path

import click

from md_cli.devices import pick_device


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
@click.option(
    "--renderer",
    default="auto",
    show_default=True,
    help="auto, torch, warp or a plugin's renderer (auto: warp where it runs).",
)
@click.option(
    "--device", default="auto", show_default=True, help="auto (cuda if available), cpu or cuda."
)
def command(
    meshes: tuple[Path, ...], out: Path, views: int, size: int, renderer: str, device: str
) -> None:
    """Render MESH files into a contact sheet: one row per mesh, VIEWS shaded views each.

    Meshes are normalised on loading and framed to fill each view.

    \b
    Example:
      md render chairs/chair_000.obj chairs/chair_001.obj -o chairs.png --views 6
    """
    from mdcore.image import render_sheet
    from mdcore.mesh_io import load_mesh

    target = pick_device(device)
    loaded = [load_mesh(path, normalize=True) for path in meshes]
    render_sheet(
        loaded, out, views=views, size=size, renderer=renderer, device=target, progress=True
    )
    click.echo(f"wrote {out} ({len(loaded)} meshes x {views} views, {size} px)")
