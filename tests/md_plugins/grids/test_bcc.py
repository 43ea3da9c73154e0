"""The bcc grid: counts, orientation, edge tables, presets, errors and the caches."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

import mdcore
from md_plugins.grids import bcc
from mdcore.cache import cache_dir
from mdcore.errors import MdError
from mdcore.geometry.tetgrid import TET_EDGE_PAIRS


@pytest.fixture(autouse=True)
def private_cache(tmp_path, monkeypatch):
    """Every test gets its own empty disk cache and in-process memo."""
    monkeypatch.setenv("MD_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(bcc, "_memo", {})


def reference_tets(r: int) -> set[frozenset[tuple[int, int, int]]]:
    """The rule read literally, in plain Python: both parities, every axis, every square."""
    sites = [s for s in itertools.product(range(r), repeat=3) if len({c % 2 for c in s}) == 1]
    square = ((1, 1), (1, -1), (-1, -1), (-1, 1))
    tets = set()
    for site, axis in itertools.product(sites, range(3)):
        u, v = (d for d in range(3) if d != axis)
        mid = list(site)
        mid[axis] += 1
        end = list(site)
        end[axis] += 2
        for q in range(4):
            corners = [tuple(site), tuple(end)]
            for su, sv in (square[q], square[(q + 1) % 4]):
                c = list(mid)
                c[u] += su
                c[v] += sv
                corners.append(tuple(c))
            if all(0 <= x < r for c in corners for x in c):
                tets.add(frozenset(corners))
    return tets


@pytest.mark.parametrize(
    ("r", "verts", "tets"), [(8, 126, 378), (16, 1022, 4410), (64, 65534, 363258)]
)
def test_counts(r, verts, tets):
    grid = bcc.build(r)
    assert (grid.num_verts, grid.num_tets, grid.resolution, grid.name) == (verts, tets, r, "bcc")
    assert grid.key == f"bcc-{r}"


def test_tets_follow_the_rule_literally():
    grid = bcc.build(8)
    lattice = grid.tensors().lattice_index.tolist()
    built = {frozenset(tuple(lattice[v]) for v in tet) for tet in grid.tensors().tets.tolist()}
    assert built == reference_tets(8)


@pytest.mark.parametrize("r", [4, 8, 16])
def test_sites_parity_positions_and_unused_corners(r):
    grid = bcc.build(r)
    ijk = grid.tensors().lattice_index
    assert ((ijk % 2 == 0).all(1) | (ijk % 2 == 1).all(1)).all()
    sites = {
        tuple(s) for s in itertools.product(range(r), repeat=3) if len({c % 2 for c in s}) == 1
    }
    assert sites - {tuple(s) for s in ijk.tolist()} == {(0, 0, 0), (r - 1, r - 1, r - 1)}
    assert torch.unique(grid.tensors().tets).numel() == grid.num_verts  # no unused vertex left
    assert grid.spacing == pytest.approx(1 / (r - 1))
    torch.testing.assert_close(grid.tensors().verts, (ijk * grid.spacing - 0.5).float())
    assert grid.tensors().verts.dtype == torch.float32
    assert grid.tensors().verts.min() == pytest.approx(
        -0.5
    ) and grid.tensors().verts.max() == pytest.approx(0.5)


@pytest.mark.parametrize("r", [4, 8, 16, 32])
def test_tets_positively_oriented_and_shaped(r):
    grid = bcc.build(r)
    corners = grid.tensors().verts.double()[grid.tensors().tets]
    a, b, c = (corners[:, i] - corners[:, 0] for i in (1, 2, 3))
    volume = (a * torch.linalg.cross(b, c)).sum(-1) / 6
    assert (volume > 0).all()
    torch.testing.assert_close(volume, torch.full_like(volume, (2 * grid.spacing) ** 3 / 6 / 2))
    # two axis-aligned edges two steps long and four body diagonals per tet
    steps = (
        grid.tensors().lattice_index[grid.tensors().tets[:, [p for p, _ in TET_EDGE_PAIRS]]]
        - grid.tensors().lattice_index[grid.tensors().tets[:, [q for _, q in TET_EDGE_PAIRS]]]
    )
    squared = (steps**2).sum(-1)
    assert ((squared == 4).sum(1) == 2).all() and ((squared == 3).sum(1) == 4).all()


@pytest.mark.parametrize("r", [4, 8, 16])
def test_edges_unique_sorted_and_consistent(r):
    grid = bcc.build(r)
    edges = grid.tensors().edges
    assert edges.dtype == torch.int64 and edges.shape[1] == 2
    assert (edges[:, 0] < edges[:, 1]).all()
    keys = edges[:, 0] * grid.num_verts + edges[:, 1]
    assert (keys[1:] > keys[:-1]).all()  # unique, in lexicographic order
    pairs = torch.tensor(TET_EDGE_PAIRS)
    assert grid.tensors().tet_edges.shape == (grid.num_tets, 6)
    assert torch.equal(
        edges[grid.tensors().tet_edges], grid.tensors().tets[:, pairs].sort(-1).values
    )
    assert torch.unique(grid.tensors().tet_edges).numel() == edges.shape[0]  # every edge used
    brute = torch.unique(grid.tensors().tets[:, pairs].sort(-1).values.reshape(-1, 2), dim=0)
    assert torch.equal(brute, edges)


def test_registered_and_presets():
    make = mdcore.get("grid", "bcc")
    assert make(resolution=8).num_tets == 378
    assert bcc.PRESETS == {"default": 64, "large": 128}
    assert bcc.resolve_resolution("large") == 128
    assert bcc.resolve_resolution("Default") == 64
    assert bcc.resolve_resolution("16") == 16
    assert make(resolution=np.int64(8)).resolution == 8


@pytest.mark.parametrize("bad", [0, 2, 3, 5, 33, -4, 4.0, True, "huge", None])
def test_bad_resolution_is_an_md_error(bad):
    with pytest.raises(MdError, match="even integer >= 4"):
        bcc.bcc_grid(bad)


def test_a_resolution_above_the_memory_bound_is_refused_before_building(monkeypatch):
    monkeypatch.setattr(bcc, "_load_or_build", lambda r: pytest.fail(f"built R={r}"))
    with pytest.raises(MdError) as error:
        bcc.bcc_grid(100_000)
    assert str(error.value) == (
        "bcc resolution 100000 is above the limit of 256: its tables alone would take about "
        "150,000,000.0 GB of memory; use 256 or less"
    )
    with pytest.raises(MdError, match="above the limit of 256"):
        bcc.num_verts(258)
    assert bcc.resolve_resolution(bcc.MAX_RESOLUTION) == 256


@pytest.mark.parametrize("r", range(4, 42, 2))
def test_num_verts_counts_without_building(r):
    assert bcc.num_verts(r) == bcc.build(r).num_verts
    assert mdcore.get("grid", "bcc").num_verts is bcc.num_verts


def test_memo_returns_the_same_grid():
    assert bcc.bcc_grid(8) is bcc.bcc_grid(8)


def test_disk_cache_round_trip(tmp_path):
    r = bcc.DISK_CACHE_MIN_RESOLUTION
    grid = bcc.bcc_grid(r)
    path = bcc.cache_path(r)
    assert path.parent.parent == tmp_path / "cache"
    assert path.name == f"bcc-{r}-v{bcc.FORMAT_VERSION}.safetensors" and path.is_file()
    assert not list(path.parent.glob("*.tmp"))
    bcc._memo.clear()
    loaded = bcc.bcc_grid(r)
    assert loaded is not grid and loaded.spacing == grid.spacing
    for field in ("verts", "tets", "edges", "tet_edges", "lattice_index"):
        mine, theirs = getattr(grid, field), getattr(loaded, field)
        assert mine.dtype == theirs.dtype and np.array_equal(mine, theirs), field


def test_corrupt_cache_is_rebuilt():
    r = bcc.DISK_CACHE_MIN_RESOLUTION
    path = bcc.cache_path(r)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a safetensors file")
    assert bcc.bcc_grid(r).num_verts == 65534
    assert path.stat().st_size > 1000  # replaced by a good file


def test_cache_dir_fallbacks(monkeypatch, tmp_path):
    monkeypatch.delenv("MD_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "meshdiffusion"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "meshdiffusion"


def test_a_deep_copy_shares_the_grid_and_its_device_tables():
    import copy
    import ctypes

    grid = bcc.bcc_grid(8)
    grid.memo("uncopyable", lambda: ctypes.pointer(ctypes.c_int(1)))  # as Warp's tables are
    copied = copy.deepcopy({"grid": grid, "tensors": grid.tensors()})
    assert copied["grid"] is grid
