"""The shape sets of ``md eval``: a folder's meshes and ``.npy`` point clouds, found and
loaded as clouds of P points.

Each shape is normalised first (:func:`normalise`): its bounding box centred at the origin
and scaled, alike on all axes, to a longest side of 1, so that it lies inside
[-0.5, 0.5]^3. A mesh has its vertices normalised (the box of the vertices its faces use),
then is sampled uniformly by area; a cloud is normalised whole, then subsampled without
replacement. Either way a shape's points come in random order, so that any prefix of them is
a uniform random subset (``md eval`` matches the first ``--emd-points`` of them by EMD).

A folder can be drawn several times at once (:func:`load_draws`): each file is read once
and sampled by one generator per draw.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from mdcore.errors import FieldError, MdError, one_line
from mdcore.geometry.mesh import Mesh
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


def draw_seeds(seed: int, draws: int) -> list[int]:
    """The point seeds of ``draws`` draws under ``seed``: draw 0 is ``seed`` itself (the draw
    ``seed`` alone gives), draw k > 0 a 32-bit hash of (seed, k) by numpy's SeedSequence.
    (torch's CPU generator keeps only the seed's low 32 bits, so ``seed + k * 2^32`` would
    repeat draw 0.)"""
    hashed = [int(np.random.SeedSequence([seed, k]).generate_state(1)[0]) for k in range(1, draws)]
    return [seed, *hashed]


def load_shapes(
    paths: Sequence[Path],
    points: int,
    *,
    seed: int = 0,
    on_shape: Callable[[], None] | None = None,
) -> torch.Tensor:
    """The shape files ``paths`` (see :func:`find_shapes`) as normalised clouds:
    [N, points, 3] float32 (one draw of :func:`load_draws`).

    One generator seeded with ``seed`` draws for the shapes in order, so the same files and
    seed give the same clouds (a folder compared with itself gives identical sets).

    :param on_shape: called after each shape.
    :raises FieldError: ``points``, more than a cloud holds (naming the file).
    :raises MdError: naming the file: unreadable, no faces, not [N, 3].
    """
    return load_draws(paths, points, [seed], on_shape=on_shape)[0]


def load_draws(
    paths: Sequence[Path],
    points: int,
    seeds: Sequence[int],
    *,
    on_shape: Callable[[], None] | None = None,
    on_mesh: Callable[[Path, Mesh], None] | None = None,
) -> torch.Tensor:
    """``len(seeds)`` independent point draws of the shape files ``paths``:
    [K, N, points, 3] float32, draw k equal to ``load_shapes(paths, points, seed=seeds[k])``.

    Each file is read once (a mesh of a sample set takes longer to read than to sample).

    :param on_shape: called after each shape.
    :param on_mesh: called with each mesh file's path and its mesh as read, in the file's
        own coordinates (md eval checks the samples' validity there).
    :raises FieldError: ``points``, more than a cloud holds (naming the file).
    :raises MdError: naming the file: unreadable, no faces, not [N, 3].
    """
    generators = [torch.Generator().manual_seed(seed) for seed in seeds]
    shapes = []
    for path in paths:
        shape = read_shape(path, points)
        if on_mesh is not None and isinstance(shape, Mesh):
            on_mesh(path, shape)
        shapes.append(torch.stack([draw_points(shape, points, g) for g in generators]))
        if on_shape is not None:
            on_shape()
    return torch.stack(shapes, 1)


def read_shape(path: Path, points: int) -> Mesh | torch.Tensor:
    """One shape file as read: a mesh in its file's coordinates, or a ``.npy`` cloud
    normalised, [M, 3] float32 with M >= ``points``.

    :raises FieldError: ``points``, more than the cloud holds.
    :raises MdError: naming the file: unreadable, no faces, not [N, 3].
    """
    if path.suffix.lower() == ".npy":
        return _read_cloud(path, points)
    return load_mesh(path, normalize=False)


def draw_points(
    shape: Mesh | torch.Tensor, points: int, generator: torch.Generator
) -> torch.Tensor:
    """[points, 3] float32 in random order from a shape :func:`read_shape` gave: a mesh
    normalised and sampled by area, a cloud's points drawn without replacement."""
    if isinstance(shape, Mesh):
        return _mesh_points(shape, points, generator)
    # a permutation even of a cloud taken whole: its file order may be anything (sorted,
    # scan lines), and the EMD reads a prefix as a random subset
    return shape[torch.randperm(len(shape), generator=generator)[:points]]


def _mesh_points(mesh: Mesh, points: int, generator: torch.Generator) -> torch.Tensor:
    # the box of the vertices faces use: a stray unreferenced vertex must not shrink the shape
    centre, scale = bounding_box_frame(mesh.verts[mesh.faces.unique()])
    return sample_surface_faces((mesh.verts - centre) * scale, mesh.faces, points, generator)[0]


def _read_cloud(path: Path, points: int) -> torch.Tensor:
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
        return normalise(torch.as_tensor(array, dtype=torch.float64)).float()
    except MdError as exc:
        raise MdError(f"{path}: {exc}") from None
