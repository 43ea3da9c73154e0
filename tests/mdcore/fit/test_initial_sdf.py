"""Where a fit starts (mdcore.fit.initial_sdf): the banded inside test against the full
winding number, and a start inside a shape thinner than the lattice."""

from __future__ import annotations

import pytest
import torch
import trimesh

from mdcore import get
from mdcore.fit import initial_sdf as start_module
from mdcore.fit.config import fit_config
from mdcore.fit.fitter import Fitter
from mdcore.fit.initial_sdf import initial_sdf
from mdcore.fit.targets import make_target
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.procedural import make_instance
from mdcore.geometry.surface_points import nearest, winding_numbers

CONFIG = fit_config("fast", iters_sdf=12, iters_offsets=24, image_size=64, eval_points=4000)


def blob() -> Mesh:
    """A box and a sphere, overlapping: not grid-aligned."""
    box = trimesh.creation.box([0.5, 0.3, 0.4])
    ball = trimesh.creation.icosphere(2, radius=0.22)
    ball.apply_translation([0.2, 0.1, 0.05])
    return Mesh.from_trimesh(trimesh.util.concatenate([box, ball]))


def open_box() -> Mesh:
    """A box with its top removed: a hole the winding number leaks through."""
    box = trimesh.creation.box([0.6, 0.6, 0.6])
    keep = box.face_normals[:, 1] < 0.5
    return Mesh.from_trimesh(trimesh.Trimesh(box.vertices, box.faces[keep], process=False))


@pytest.mark.parametrize("shape", ["chair", "mug", "blob", "open box"])
def test_banded_inside_test_equals_the_full_winding_number(shape, monkeypatch):
    grid = get("grid", "bcc")(resolution=24)
    if shape in ("chair", "mug"):
        mesh = Mesh.from_trimesh(make_instance(shape, get("shape", shape), 0, 1)[0])
    else:
        mesh = blob() if shape == "blob" else open_box()
    target = make_target(mesh, CONFIG, torch.device("cpu"))
    distance = (
        grid.tensors().verts - target.points[nearest(grid.tensors().verts, target.points)]
    ).norm(dim=1)
    evaluated = []
    exact = start_module._winding_inside

    def counting(points, mesh):
        evaluated.append(points.shape[0])
        return exact(points, mesh)

    monkeypatch.setattr(start_module, "_winding_inside", counting)
    banded = start_module.inside_vertices(grid, target.mesh, distance)
    full = winding_numbers(grid.tensors().verts, target.mesh.verts, target.mesh.faces) > 0.5
    assert torch.equal(banded, full)
    assert 0 < full.sum() < grid.num_verts
    if shape != "open box":
        assert sum(evaluated) < 0.6 * grid.num_verts  # the far field was decided by samples


def test_a_shape_thinner_than_the_lattice_still_fits():
    # a plate 0.02 thick between the vertex planes z = 0 and z = 1/32 of the R=16 grid: no
    # vertex is inside it, and without a start inside the fit had no surface at all
    plate = trimesh.creation.box([0.8, 0.6, 0.02])
    plate.apply_translation([0.0, 0.0, 0.015])
    mesh = Mesh.from_trimesh(plate)
    f = Fitter(
        get("grid", "bcc")(resolution=16),
        get("extractor", "marching-tets")(),
        get("renderer", "torch")(device="cpu"),
        CONFIG,
        torch.device("cpu"),
    )
    target = make_target(mesh, CONFIG, torch.device("cpu"))
    start = initial_sdf(f.grid, [target], CONFIG)[0]
    verts = f.grid.tensors("cpu").verts
    assert not ((verts[:, 2] > 0.005) & (verts[:, 2] < 0.025)).any()
    assert (start < 0).any()
    (result,) = f.fit([target])
    # within a fifth of a lattice step, squared, of the plate (0.0039 is one step squared)
    assert result.chamfer < 0.2 * f.grid.spacing**2, result.chamfer / f.grid.spacing**2
