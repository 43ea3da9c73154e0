"""``md view``: a sample set, a dataset, a run or a folder of meshes as an offline 3-D
gallery: a page of turntable thumbnails and a three.js viewer that opens from disk."""

from __future__ import annotations

from pathlib import Path

import click

from md_cli.options import component_option, device_option
from mdcore.errors import MdError


@click.command("view")
@click.argument("path", type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--out",
    type=click.Path(path_type=Path),
    help="Gallery folder to write (index.html and its files); a new or empty folder, or an "
    "earlier gallery with --overwrite.",
)
@click.option(
    "--serve",
    is_flag=True,
    help="Serve the gallery on 127.0.0.1 until Ctrl-C (without --out: "
    "from a temp folder, removed afterwards).",
)
@click.option(
    "--port",
    default=8000,
    show_default=True,
    type=click.IntRange(0, 65535),
    help="Port of --serve (0: any free one).",
)
@click.option(
    "--views",
    default=16,
    show_default=True,
    type=click.IntRange(1, 72),
    help="Frames of each turntable thumbnail (one turn at 20 degrees elevation).",
)
@click.option(
    "--size",
    default=160,
    show_default=True,
    type=click.IntRange(32, 512),
    help="Pixels of a thumbnail frame (square per mesh).",
)
@click.option("--overwrite", is_flag=True, help="Replace the gallery already in --out.")
@component_option(
    "renderer", help="The renderer of the thumbnails (md plugins lists them), or auto."
)
@device_option
def command(
    path: Path,
    out: Path | None,
    serve: bool,
    port: int,
    views: int,
    size: int,
    overwrite: bool,
    renderer: str,
    device,
) -> None:
    """Write an offline 3-D gallery of PATH: a sample set (md sample's folder), a fit
    dataset (md fit's: each fit beside its source mesh, with chamfer and normal
    consistency), a training run (md train's: its loss curve and the newest sample set in
    the run folder) or any folder of meshes (searched recursively).

    OUT/index.html opens from disk, with no network: a grid of turntable thumbnails (they
    turn while pointed at; 60 a page), and a viewer to orbit, zoom, toggle wireframe and
    flat shading, with each shape's metadata (seed, sampler, steps, family; chamfer and NC
    for fits). Its only third-party code is three.js, vendored (OUT/viewer/three/LICENSE);
    each mesh is a GLB inside OUT/meshes/NNNN-P.js, loaded when its shape is opened. The
    thumbnails are rendered here, by md's renderer: about 0.1 s a shape at the defaults on
    an idle 2-core CPU (docs/viewing.md).

    \b
    Example:
      md sample --n 8 --out chairs
      md view chairs -o chairs-view          # then open chairs-view/index.html
      md view grids -o grids-view --views 8  # a dataset: sources beside their fits
      md view runs/chairs --serve --port 8080
    """
    import functools
    import shutil
    import sys
    import tempfile
    from contextlib import ExitStack

    from tqdm import tqdm

    from md_cli import components
    from md_cli.gallery import kinds
    from md_cli.gallery.build import build_gallery, check_out
    from md_cli.gallery.serve import open_server
    from md_cli.gallery.serve import serve as serve_until_stopped

    if out is None and not serve:
        raise MdError("give --out FOLDER to write the gallery into, or --serve to serve it")
    if out is not None and out.suffix.lower() in (".html", ".htm"):
        raise MdError(
            f"--out {out}: give a folder; md view writes index.html and its files into it"
        )
    if out is not None:
        check_out(out, overwrite)
    gallery = kinds.read(path, functools.cache(lambda: components.extractor("auto", device)))
    with ExitStack() as stack:
        if out is None:
            out = Path(tempfile.mkdtemp(prefix="md-view-")) / "gallery"
            stack.callback(shutil.rmtree, out.parent, ignore_errors=True)
        server = open_server(out, port) if serve else None  # a taken port fails before the work
        backend = components.renderer(renderer, device)
        with tqdm(total=len(gallery.entries), desc="view", unit="shape") as bar:
            data = build_gallery(
                gallery,
                out,
                backend,
                frames=views,
                size=size,
                on_entry=bar.update,
                on_note=lambda text: tqdm.write(f"md view: {text}", file=sys.stderr),
            )
        meshes = sum(pane["mesh"] is not None for e in data["entries"] for pane in e["panes"])
        click.echo(f"{len(data['entries'])} shapes, {meshes} meshes -> {out / 'index.html'}")
        if server is not None:
            serve_until_stopped(
                server, lambda url: click.echo(f"serving {out} at {url} (Ctrl-C stops)")
            )
