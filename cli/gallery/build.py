"""Building a gallery folder: each entry's meshes and thumbnail, then the page. It is built
in a temp folder beside OUT and renamed into place, so OUT holds a whole gallery or is left
as it was."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from md_cli.gallery.assets import first_azimuth, mesh_script, turntable
from md_cli.gallery.entries import Entry, Gallery, Pane
from md_cli.gallery.page import DATA_FORMAT, write_page
from mdcore.atomic import make_dirs, temp_name, write_error
from mdcore.errors import MdError
from mdcore.geometry.mesh import Mesh
from mdcore.render.backend import Renderer
from mdcore.render.png import write_png

#: what marks index.html as a page md view wrote (its template holds it)
MARK = '<meta name="generator" content="md view">'
#: surface samples of each mesh for a fit's normal consistency: on 6 chairs fitted at R=24,
#: NC read 0.002-0.011 below its value at 30,000 (md bench fit's), in a quarter of the time
NC_POINTS = 5_000


def check_out(out: Path, overwrite: bool) -> None:
    """Check, before anything is built, that the gallery may go to ``out``: a new or empty
    folder, or with ``overwrite`` one that holds an earlier gallery (it is replaced whole).

    :raises MdError: ``out`` is a file, holds other files, or a gallery without
        ``overwrite``.
    """
    if out.exists() and not out.is_dir():
        raise MdError(f"--out {out} is a file; give a folder")
    if not out.is_dir() or not any(out.iterdir()):
        return
    index = out / "index.html"
    if not (index.is_file() and MARK in index.read_text(encoding="utf-8", errors="replace")):
        raise MdError(
            f"--out {out} holds files that are not a gallery; give a new or empty folder "
            "(md view replaces the whole folder)"
        )
    if not overwrite:
        raise MdError(
            f"--out {out} already holds a gallery; give another --out, or --overwrite to replace it"
        )


def build_gallery(
    gallery: Gallery,
    out: Path,
    renderer: Renderer,
    *,
    frames: int = 16,
    size: int = 160,
    on_entry: Callable[[], None] | None = None,
    on_note: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Write the gallery folder ``out`` (checked first with :func:`check_out`).

    :param frames: turntable frames of each thumbnail, ``size`` px square a mesh.
    :param on_entry: called as each entry is done.
    :param on_note: called with one line for each mesh that cannot be shown, and why.
    :returns: the page's data (what gallery.js reads).
    """
    note = on_note or _ignore
    temp = temp_name(out)
    try:
        make_dirs(temp / "meshes")
        make_dirs(temp / "thumbs")
        entries = []
        for index, entry in enumerate(gallery.entries):
            entries.append(_build_entry(temp, index, entry, renderer, frames, size, note))
            if on_entry is not None:
                on_entry()
        data = _page_data(gallery, entries, frames, size)
        write_page(temp, data)
        _replace(out, temp)
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        raise
    return data


def _page_data(gallery: Gallery, entries: list[dict], frames: int, size: int) -> dict[str, Any]:
    """What gallery.js reads (index.html holds it as JSON)."""
    return {
        "format": DATA_FORMAT,
        "kind": gallery.kind,
        "title": gallery.title,
        "about": gallery.about,
        "note": gallery.note,
        "loss": gallery.loss,
        "frames": frames,
        "size": size,
        "azimuth": first_azimuth(frames),  # where the viewer's camera starts
        "panes": max((len(entry["panes"]) for entry in entries), default=1),
        "entries": entries,
    }


def _ignore(text: str) -> None:
    pass


def _replace(out: Path, built: Path) -> None:
    """``built`` renamed to ``out``; an earlier ``out`` (empty, or a gallery) goes."""
    old = temp_name(out) if out.exists() else None
    try:
        if old is not None:
            os.rename(out, old)
        os.rename(built, out)
    except OSError as exc:
        raise write_error(out, exc) from None
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _build_entry(
    folder: Path,
    index: int,
    entry: Entry,
    renderer: Renderer,
    frames: int,
    size: int,
    note: Callable[[str], None],
) -> dict[str, Any]:
    """Entry ``index``'s meshes (meshes/NNNN-P.js) and thumbnail (thumbs/NNNN.png) in
    ``folder``; :returns: its data for the page."""
    loaded = [_load(pane) for pane in entry.panes]
    for pane, (_, why) in zip(entry.panes, loaded, strict=True):
        if why and pane.load is not None:
            note(f"{entry.title}: {why}")
    meshes = [mesh for mesh, _ in loaded]
    fields = {**entry.fields, **_counts(entry.panes, meshes)}
    if entry.scored and None not in meshes:
        fields["NC"] = _normal_consistency(*meshes)
    panes = [
        _write_pane(folder, f"meshes/{index:04d}-{p}.js", pane.label, mesh, why)
        for p, (pane, (mesh, why)) in enumerate(zip(entry.panes, loaded, strict=True))
    ]
    thumb = None
    if any(mesh is not None for mesh in meshes):
        thumb = f"thumbs/{index:04d}.png"
        write_png(folder / thumb, turntable(meshes, renderer, frames=frames, size=size))
    return {
        "title": entry.title,
        "caption": entry.caption,
        "fields": fields,
        "panes": panes,
        "thumb": thumb,
    }


def _write_pane(folder: Path, name: str, label: str, mesh: Mesh | None, why: str) -> dict:
    """``folder/name``, the script of ``mesh`` (none without one); :returns: the pane's data."""
    if mesh is None:
        return {"label": label, "mesh": None, "faces": 0, "note": why}
    (folder / name).write_text(mesh_script(mesh, name), encoding="ascii")
    return {"label": label, "mesh": name, "faces": mesh.num_faces, "note": why}


def _load(pane: Pane) -> tuple[Mesh | None, str]:
    """The pane's mesh, or None and why there is none."""
    if pane.load is None:
        return None, pane.note
    try:
        mesh = pane.load()
    except MdError as exc:
        return None, str(exc)
    return (None, "empty: no surface") if mesh.is_empty else (mesh, "")


def _counts(panes: list[Pane], meshes: list[Mesh | None]) -> dict[str, int]:
    """Faces and vertices of each mesh shown (``fit faces``... when there are several)."""
    counts = {}
    for pane, mesh in zip(panes, meshes, strict=True):
        if mesh is not None:
            prefix = f"{pane.label} " if len(panes) > 1 else ""
            counts[f"{prefix}faces"] = mesh.num_faces
            counts[f"{prefix}vertices"] = mesh.num_verts
    return counts


def _normal_consistency(source: Mesh, fit: Mesh) -> float:
    """Normal consistency of ``fit`` against ``source`` (1: the same surface), to 4 places."""
    from mdcore.eval.surface_quality import surface_quality

    quality = surface_quality(fit.as_torch(), source.as_torch(), points=NC_POINTS)
    return round(quality.normal_consistency, 4)
