"""Procedural shape families: deterministic, valid closed parts, real variety, real holes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from md_plugins.shapes.chair import chair
from md_plugins.shapes.lamp import lamp
from md_plugins.shapes.mug import mug
from md_plugins.shapes.table import table
from mdcore.geometry.mesh_io import save_mesh
from mdcore.registry import Registry

FAMILIES = {"chair": chair, "table": table, "lamp": lamp, "mug": mug}


def _make(family: str, seed: int) -> tuple[trimesh.Trimesh, dict]:
    return FAMILIES[family](np.random.default_rng(seed))


def _winding(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Generalised winding number of closed ``mesh`` at ``points`` [P, 3]: 1 inside, 0 outside."""
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)][None] - points[:, None, None, :]
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    dots = (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
    return (2 * np.arctan2(det, la * lb * lc + dots)).sum(-1) / (4 * np.pi)


def test_the_families_are_registered_through_the_hook() -> None:
    registry = Registry(entry_points=False)
    assert set(FAMILIES) <= set(registry.names("shape"))
    for name, factory in FAMILIES.items():
        entry = registry.entry("shape", name)
        assert entry.factory is factory
        assert entry.provider == "built-in" and entry.description


@pytest.mark.parametrize("family", FAMILIES)
def test_same_seed_same_bytes_other_seed_other_mesh(family: str, tmp_path) -> None:
    first, params = _make(family, 7)
    again, params_again = _make(family, 7)
    assert params == params_again
    assert first.vertices.tobytes() == again.vertices.tobytes()
    assert first.faces.tobytes() == again.faces.tobytes()
    a = save_mesh(first, tmp_path / "a.obj").read_bytes()
    b = save_mesh(again, tmp_path / "b.obj").read_bytes()
    assert a == b
    other, other_params = _make(family, 8)
    assert other_params != params
    assert other.vertices.shape != first.vertices.shape or not np.allclose(
        other.vertices, first.vertices
    )


@pytest.mark.parametrize("family", FAMILIES)
def test_every_instance_is_valid(family: str) -> None:
    for seed in range(20):
        mesh, params = _make(family, seed)
        where = f"{family} seed {seed}"
        verts = np.asarray(mesh.vertices)
        assert np.isfinite(verts).all(), where
        assert np.abs(verts).max() <= 0.45 + 1e-9, where
        assert mesh.extents.max() == pytest.approx(0.9), where
        np.testing.assert_allclose(mesh.bounds.sum(axis=0), 0.0, atol=1e-9, err_msg=where)
        assert 0 < len(mesh.faces) <= 3000, where
        json.dumps(params)  # JSON-serialisable as it is
        parts = mesh.split(only_watertight=False)
        assert len(parts) >= 2, where
        for part in parts:
            assert part.is_watertight and part.is_winding_consistent, where
            assert part.volume > 0, where  # outward winding
            # thin parts stay resolvable on a 64^3 grid: >= 1.5% of the 0.9 extent
            thinnest = part.bounding_box_oriented.primitive.extents.min()
            assert thinnest >= 0.015 * 0.9, f"{where}: a part {thinnest:.4f} thick"


VARIETY = {
    "chair": {
        "arms": {True, False},
        "base": {"legs", "pedestal"},
        "back_style": {"solid", "slats", "rails"},
        "leg_style": {"square", "round"},
        "seat_shape": {"rect", "round"},
    },
    "table": {"top_shape": {"rect", "square", "round"}, "base": {"legs", "pedestal"}},
    "lamp": {
        "shade_style": {"cone", "drum", "bell", "dome"},
        "stem_style": {"straight", "angled"},
        "base_style": {"disc", "dome", "stepped"},
    },
    "mug": {
        "body": {"straight", "tapered", "barrel"},
        "foot": {True, False},
        "handle_profile": {"round", "flat"},
    },
}


@pytest.mark.parametrize("family", FAMILIES)
def test_parameters_vary(family: str) -> None:
    seen: dict[str, set] = {key: set() for key in VARIETY[family]}
    proportions = set()
    for seed in range(50):
        mesh, params = _make(family, seed)
        proportions.add(tuple(np.round(mesh.extents, 3)))
        for key in seen:
            if key in params:
                seen[key].add(params[key])
    assert seen == VARIETY[family]
    assert len(proportions) > 40  # the numbers vary too, not only the styles


def test_pedestal_chairs_stand_on_star_feet() -> None:
    for seed in range(40):
        mesh, params = _make("chair", seed)
        if params["base"] != "pedestal":
            continue
        parts = len(mesh.split(only_watertight=False))
        assert params["feet"] in (4, 5)
        assert parts >= 1 + 2 + params["feet"]  # seat, column + hub, one bar per foot


def _straight_mug() -> tuple[trimesh.Trimesh, dict]:
    for seed in range(50):
        mesh, params = _make("mug", seed)
        if params["body"] == "straight":
            return mesh, params
    raise AssertionError("no straight mug in 50 seeds")


def _cup_frame(cup: trimesh.Trimesh) -> tuple[np.ndarray, float, float]:
    """The cup's axis point (x, z), its bottom and its height (model height 1)."""
    lo, hi = cup.bounds
    return (lo + hi)[[0, 2]] / 2, float(lo[1]), float(hi[1] - lo[1])


def test_a_mug_is_hollow_with_an_open_top_and_a_closed_floor() -> None:
    mesh, params = _straight_mug()
    cup = max(mesh.split(only_watertight=False), key=lambda m: len(m.faces))
    (ax, az), bottom, height = _cup_frame(cup)
    wall_mid = (params["radius"] - params["wall"] / 2) * height
    probe = np.array(
        [
            [ax, bottom + 0.5 * height, az],  # the cavity
            [ax, bottom + height + 0.01, az],  # above the open top
            [ax, bottom + 0.5 * params["floor"] * height, az],  # in the floor
            [ax + wall_mid, bottom + 0.5 * height, az],  # in the wall
            [ax - wall_mid, bottom + 0.5 * height, az],
        ]
    )
    np.testing.assert_allclose(_winding(cup, probe), [0, 0, 1, 1, 1], atol=1e-6)


def test_a_mug_handle_makes_a_hole() -> None:
    mesh, params = _straight_mug()
    cup, handle = sorted(mesh.split(only_watertight=False), key=lambda m: -len(m.faces))
    (ax, az), _, height = _cup_frame(cup)
    verts = np.asarray(handle.vertices)
    middle = handle.bounds.mean(axis=0)
    # both ends of the handle are buried in the cup's wall ...
    buried = _winding(cup, verts) > 0.5
    assert buried[verts[:, 1] > middle[1]].any() and buried[verts[:, 1] < middle[1]].any()
    # ... without reaching into the cavity ...
    inner = (params["radius"] - params["wall"]) * height
    assert np.hypot(verts[:, 0] - ax, verts[:, 2] - az).min() > inner
    # ... and the middle of the handle's box is empty space inside the handle's hull
    assert abs(_winding(handle, middle[None])[0]) < 1e-6
    assert abs(_winding(cup, middle[None])[0]) < 1e-6
    hull = handle.convex_hull
    offsets = (hull.face_normals * hull.triangles[:, 0]).sum(axis=1)
    assert (hull.face_normals @ middle < offsets).all()
