"""The shape sets of ``md eval``: a folder's meshes and ``.npy`` point clouds, found and
loaded as clouds of P points.

Each shape is normalised first (:func:`normalise`): its bounding box centred at the origin
and scaled, alike on all axes, to a longest side of 1, so that it lies inside
[-0.5, 0.5]^3. A mesh has its vertices normalised (the box of the vertices its faces use),
then is sampled uniformly by area; a cloud is normalised whole, then subsampled without
replacement.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from mdcore.errors import FieldError, MdError, one_line
from mdcore.geometry.mesh_io import READ_FORMATS, load_mesh
from mdcore.geometry.surface_points import sample_surface_faces

#: what a folder's shapes may be: the meshes md reads, and point clouds saved by numpy.save
SHAPE_SUFFIXES: tuple[str, ...] = (*READ_FORMATS, ".npy")
#: the first bytes of every .npy file
NPY_MAGIC = b"\x93NUMPY"


def bounding_box_frame(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(centre [..., 1, 3], scale [..., 1, 1])`` such that ``(points - centre) * scale`` has
    its bounding box centred at the origin and a longest side of 1.

    :param points: [P, 3] or [N, P, 3] (each shape its own box).
    :raises MdError: all points of a shape coincide (there is nothing to scale).
    """
    lo, hi = points.amin(-2, keepdim=True), points.amax(-2, keepdim=True)
    longest = (hi - lo).amax(-1, keepdim=True)
    if not bool((longest > 0).all()):
        raise MdError("all points coincide, so the shape cannot be scaled to longest side 1")
    return (lo + hi) / 2, 1 / longest


def normalise(points: torch.Tensor) -> torch.Tensor:
    """``points`` [P, 3] or [N, P, 3] moved and scaled, each shape alike on all axes, so that
    its bounding box is centred at the origin with longest side 1 (inside [-0.5, 0.5]^3).

    :raises MdError: all points of a shape coincide.
    """
    centre, scale = bounding_box_frame(points)
    return (points - centre) * scale


def find_shapes(folder: str | Path) -> list[Path]:
    """Every mesh and ``.npy`` cloud under ``folder`` (recursively), sorted by path; other
    files (records, previews, logs) are left alone.

    :raises MdError: ``folder`` is not a folder or holds no shape.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise MdError(f"{folder}: not a folder; give a folder of meshes or .npy point clouds")
    found = sorted(
        p for p in folder.rglob("*") if p.suffix.lower() in SHAPE_SUFFIXES and p.is_file()
    )
    if not found:
        raise MdError(
            f"{folder}: no shapes in it; put meshes ({' '.join(READ_FORMATS)}) or .npy point "
            "clouds of shape [N, 3] there"
        )
    return found


def load_shapes(
    paths: Sequence[Path],
    points: int,
    *,
    seed: int = 0,
    on_shape: Callable[[], None] | None = None,
) -> torch.Tensor:
    """The shape files ``paths`` (see :func:`find_shapes`) as normalised clouds:
    [N, points, 3] float32.

    One generator seeded with ``seed`` draws for the shapes in order, so the same files and
    seed give the same clouds (a folder compared with itself gives identical sets).

    :param on_shape: called after each shape.
    :raises FieldError: ``points``, more than a cloud holds (naming the file).
    :raises MdError: naming the file: unreadable, no faces, not [N, 3].
    """
    generator = torch.Generator().manual_seed(seed)
    clouds = []
    for path in paths:
        clouds.append(shape_points(path, points, generator))
        if on_shape is not None:
            on_shape()
    return torch.stack(clouds)


def shape_points(path: Path, points: int, generator: torch.Generator) -> torch.Tensor:
    """[points, 3] float32 of one shape file, normalised: a mesh sampled by area, or a
    ``.npy`` cloud subsampled without replacement (taken whole when it has ``points``)."""
    if path.suffix.lower() == ".npy":
        return _cloud_points(path, points, generator)
    return _mesh_points(path, points, generator)


def _mesh_points(path: Path, points: int, generator: torch.Generator) -> torch.Tensor:
    mesh = load_mesh(path, normalize=False)
    # the box of the vertices faces use: a stray unreferenced vertex must not shrink the shape
    centre, scale = bounding_box_frame(mesh.verts[mesh.faces.unique()])
    return sample_surface_faces((mesh.verts - centre) * scale, mesh.faces, points, generator)[0]


def _cloud_points(path: Path, points: int, generator: torch.Generator) -> torch.Tensor:
    with path.open("rb") as file:
        start = file.read(len(NPY_MAGIC))
    if start != NPY_MAGIC:  # numpy would take it for a pickle and say that
        raise MdError(
            f"{path}: not a readable .npy file: it lacks the header numpy.save writes "
            "(binary garbage, or another format renamed .npy)"
        )
    try:
        array = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError, OSError, EOFError, ... by cause
        raise MdError(f"{path}: unreadable .npy file ({one_line(exc)})") from None
    if array.ndim != 2 or array.shape[1] != 3 or array.dtype.kind not in "iuf":
        raise MdError(
            f"{path}: expected a point cloud of shape [N, 3], got {array.dtype} {list(array.shape)}"
        )
    if not np.isfinite(array).all():
        raise MdError(f"{path}: the cloud has NaN or infinite coordinates")
    if len(array) < points:
        raise FieldError(
            "points",
            points,
            f"{path}: {len(array)} points, fewer than asked for; ask for {len(array)} or fewer",
        )
    try:
        cloud = normalise(torch.as_tensor(array, dtype=torch.float64)).float()
    except MdError as exc:
        raise MdError(f"{path}: {exc}") from None
    if len(cloud) > points:
        cloud = cloud[torch.randperm(len(cloud), generator=generator)[:points]]
    return cloud
