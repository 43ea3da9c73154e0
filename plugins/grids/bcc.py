"""The body-centred cubic (BCC) tetrahedral grid.

Lattice sites (i, j, k) in [0, R)^3 whose indices are all even or all odd. Every tet joins two
even sites two steps apart along an axis (its "long" edge) with two consecutive corners of the
square of odd sites around that edge; each tet also has one long odd edge, so generating from
even edges only yields every tet exactly once. A tet is kept when its four corners are inside
the lattice. Vertices are numbered in lattice order (flat index ``i*R*R + j*R + k``), which
lets edges be numbered without sorting: the seven positive neighbour offsets of a site, in
increasing flat order, list a vertex's edges in increasing order of their second vertex.

Grids are memoised in-process and cached on disk (safetensors) for large R.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mdcore.atomic import atomic_write
from mdcore.cache import cache_dir
from mdcore.errors import MdError
from mdcore.geometry.tetgrid import TET_EDGE_PAIRS, TetGrid
from mdcore.hookspecs import hookimpl

NAME = "bcc"

#: named resolutions accepted in place of an integer R
PRESETS: dict[str, int] = {"default": 64, "large": 128}

#: bump when the construction or the stored fields change; old cache files are then ignored
FORMAT_VERSION = 1

#: grids at least this large are cached on disk (smaller ones build in milliseconds)
DISK_CACHE_MIN_RESOLUTION = 64

#: largest R accepted: the tables take about 150 bytes per lattice site (2.5 GB at R=256,
#: 20 GB at 512) before a fit or a denoiser adds its own copies
MAX_RESOLUTION = 256

_FIELDS = ("verts", "tets", "edges", "tet_edges", "lattice_index")

_memo: dict[int, TetGrid] = {}


def resolve_resolution(resolution: int | str) -> int:
    """R from an integer or a preset name; raises :class:`MdError` unless even and in
    [4, :data:`MAX_RESOLUTION`]."""
    if isinstance(resolution, str):
        key = resolution.strip().lower()
        if key in PRESETS:
            return PRESETS[key]
        if not key.isdigit():
            presets = ", ".join(f"{k}={v}" for k, v in PRESETS.items())
            raise MdError(
                f"unknown bcc resolution {resolution!r}; give an even integer >= 4 or a "
                f"preset ({presets})"
            )
        resolution = int(key)
    if isinstance(resolution, bool) or not isinstance(resolution, int | np.integer):
        raise MdError(f"bcc resolution must be an even integer >= 4, got {resolution!r}")
    if resolution < 4 or resolution % 2:
        raise MdError(
            f"bcc resolution must be an even integer >= 4, got {resolution}; try 32 or 64"
        )
    if resolution > MAX_RESOLUTION:
        gigabytes = 150 * float(resolution) ** 3 / 1e9
        raise MdError(
            f"bcc resolution {resolution} is above the limit of {MAX_RESOLUTION}: its tables "
            f"alone would take about {gigabytes:,.1f} GB of memory; use {MAX_RESOLUTION} or less"
        )
    return int(resolution)


def num_verts(resolution: int | str) -> int:
    """V of the grid of resolution R, without building it: the R^3/4 sites of the BCC
    lattice less the two corners that no tet reaches (checked against :func:`build`)."""
    r = resolve_resolution(resolution)
    return r**3 // 4 - 2


def bcc_grid(resolution: int | str = "default") -> TetGrid:
    """The BCC grid of resolution R (an even integer >= 4, or a key of :data:`PRESETS`).

    Built once per process; grids with ``R >= DISK_CACHE_MIN_RESOLUTION`` are also cached in
    :func:`mdcore.cache.cache_dir`.
    """
    r = resolve_resolution(resolution)
    grid = _memo.get(r)
    if grid is None:
        grid = _load_or_build(r)
        _memo[r] = grid
    return grid


bcc_grid.num_verts = num_verts  # lets a record's vertex count be checked before building


# construction ---------------------------------------------------------------------------


def _tet_templates() -> np.ndarray:
    """[12, 4, 3] corner offsets of the tets around an even long edge from the origin.

    Per axis a, the edge runs from 0 to 2*e_a; the odd square around its midpoint e_a has
    corners e_a + (+-1, +-1) on the two other axes, walked in cyclic order. Each template is
    positively oriented.
    """
    square = ((1, 1), (1, -1), (-1, -1), (-1, 1))
    templates = []
    for axis in range(3):
        others = [d for d in range(3) if d != axis]
        for q in range(4):
            tet = np.zeros((4, 3), dtype=np.int64)
            tet[1, axis] = 2
            for corner, (su, sv) in zip((2, 3), (square[q], square[(q + 1) % 4]), strict=True):
                tet[corner, axis] = 1
                tet[corner, others[0]] = su
                tet[corner, others[1]] = sv
            if _signed_volume6(tet.astype(np.float64)) < 0:
                tet[[2, 3]] = tet[[3, 2]]
            templates.append(tet)
    return np.stack(templates)


def _signed_volume6(tet: np.ndarray) -> np.ndarray:
    """Six times the signed volume of ``tet`` [..., 4, 3]."""
    a, b, c = (tet[..., i, :] - tet[..., 0, :] for i in (1, 2, 3))
    return np.einsum("...i,...i->...", a, np.cross(b, c))


def _lattice_tets(r: int) -> np.ndarray:
    """[T, 4] flat lattice indices of all tets, positively oriented."""
    chunks = []
    for template in _tet_templates():
        # the even starts for which every corner stays in [0, r), axis by axis
        bounds = zip(template.min(0), template.max(0), strict=True)
        axes = [np.arange(-lo + (lo % 2), r - hi, 2) for lo, hi in bounds]
        starts = (axes[0][:, None, None] * r + axes[1][None, :, None]) * r + axes[2]
        offsets = (template[:, 0] * r + template[:, 1]) * r + template[:, 2]
        chunks.append(starts.reshape(-1, 1) + offsets)
    return np.concatenate(chunks)


def _positive_offsets(r: int) -> np.ndarray:
    """The seven flat offsets from a site to a neighbour with a larger flat index, sorted."""
    axial = [2 * r * r, 2 * r, 2]
    diagonal = [r * r + dj * r + dk for dj in (-1, 1) for dk in (-1, 1)]
    return np.array(sorted(axial + diagonal), dtype=np.int64)


def build(r: int) -> TetGrid:
    """Construct the BCC grid of resolution ``r`` (no caching)."""
    flat_tets = _lattice_tets(r)
    used = np.zeros(r**3, dtype=bool)
    used[flat_tets.ravel()] = True
    site_of_vertex = np.flatnonzero(used)
    vertex_of_site = np.full(r**3, -1, dtype=np.int64)
    vertex_of_site[site_of_vertex] = np.arange(site_of_vertex.size)
    tets = vertex_of_site[flat_tets]

    # Edge key = (smaller vertex) * 7 + rank of the flat offset to the larger one. Keys sort
    # exactly as (a, b) pairs do, so marking the used keys numbers the edges in sorted order.
    offsets = _positive_offsets(r)
    slot_of_offset = np.zeros(offsets[-1] + 1, dtype=np.int64)
    slot_of_offset[offsets] = np.arange(offsets.size)
    p, q = (list(side) for side in zip(*TET_EDGE_PAIRS, strict=True))
    slot = slot_of_offset[np.abs(flat_tets[:, p] - flat_tets[:, q])]  # [T, 6]
    # vertex numbers grow with flat indices, so the smaller vertex is the smaller site
    keys = np.minimum(tets[:, p], tets[:, q]) * offsets.size + slot
    key_used = np.zeros(site_of_vertex.size * offsets.size, dtype=bool)
    key_used[keys.ravel()] = True
    edge_of_key = np.cumsum(key_used) - 1
    edge_keys = np.flatnonzero(key_used)
    first = edge_keys // offsets.size
    second = vertex_of_site[site_of_vertex[first] + offsets[edge_keys % offsets.size]]

    lattice = np.stack(np.unravel_index(site_of_vertex, (r, r, r)), -1)
    spacing = 1.0 / (r - 1)
    return TetGrid(
        name=NAME,
        resolution=r,
        verts=(lattice * spacing - 0.5).astype(np.float32),
        tets=tets,
        edges=np.stack([first, second], -1),
        tet_edges=np.ascontiguousarray(edge_of_key[keys]),
        lattice_index=lattice.astype(np.int64),
        spacing=spacing,
    )


# disk cache -----------------------------------------------------------------------------


def cache_path(r: int) -> Path:
    return cache_dir() / "grids" / f"{NAME}-{r}-v{FORMAT_VERSION}.safetensors"


def _metadata(r: int) -> dict[str, str]:
    return {"grid": NAME, "resolution": str(r), "format_version": str(FORMAT_VERSION)}


def _load_or_build(r: int) -> TetGrid:
    if r < DISK_CACHE_MIN_RESOLUTION:
        return build(r)
    path = cache_path(r)
    grid = _load(path, r)
    if grid is None:
        grid = build(r)
        _save(path, grid)
    return grid


def _load(path: Path, r: int) -> TetGrid | None:
    """The cached grid, or ``None`` when missing, stale or unreadable (it is then rebuilt)."""
    from safetensors import safe_open

    if not path.is_file():
        return None
    try:
        with safe_open(str(path), framework="np") as f:
            if f.metadata() != _metadata(r):
                return None
            arrays = {name: f.get_tensor(name) for name in _FIELDS}
        arrays = {
            name: a.astype(np.int64) if a.dtype == np.int32 else a for name, a in arrays.items()
        }
    except Exception:  # a truncated or foreign file is just a cache miss
        return None
    return TetGrid(name=NAME, resolution=r, spacing=1.0 / (r - 1), **arrays)


def _compact(array: np.ndarray) -> np.ndarray:
    """Index tables as int32 on disk: half the bytes, and every index of R <= 256 fits."""
    return np.ascontiguousarray(array.astype(np.int32) if array.dtype == np.int64 else array)


def _save(path: Path, grid: TetGrid) -> None:
    """Write atomically (temp file + rename); an unwritable cache dir only costs a rebuild."""
    from safetensors.numpy import save_file

    arrays = {name: _compact(getattr(grid, name)) for name in _FIELDS}
    try:
        atomic_write(
            path, lambda tmp: save_file(arrays, str(tmp), metadata=_metadata(grid.resolution))
        )
    except OSError:
        return


@hookimpl
def md_register_grids(register) -> None:
    presets = ", ".join(f"{k}={v}" for k, v in PRESETS.items())
    register(
        NAME,
        bcc_grid,
        description=(
            f"body-centred cubic tet grid, any even R in [4, {MAX_RESOLUTION}] (presets: {presets})"
        ),
    )
