"""Single-view completion: which vertices a view determines, and the replacement loop holding
them (exactly, or free in the last steps) while seeds change only the rest."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from mdcore import get
from mdcore.diffusion.completion import TOLERANCE_STEPS, known_vertices, view_condition
from mdcore.diffusion.pipeline import Condition
from mdcore.fit.depth_view import render_view
from mdcore.fit.fitter import FitResult
from mdcore.fit.view_camera import ViewCamera
from mdcore.geometry.hull import close_at_hull
from mdcore.geometry.mesh import Mesh
from mdcore.train.checkpoint import load_checkpoint
from tests.runs import run_pipeline

GRID = get("grid", "bcc")(resolution=16)
FACE_Z = 0.25  # the box's face towards the camera


def front_view(fov_deg: float = 30.0):
    """A box (x in [-0.3, 0.3], y in [-0.2, 0.2], z in [-0.25, 0.25]) seen from +z."""
    box = Mesh.from_trimesh(trimesh.creation.box([0.6, 0.4, 2 * FACE_Z]))
    camera = ViewCamera((0.0, 0.0, 2.5), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), fov_deg, (96, 96))
    return render_view(box, camera, get("renderer", "torch")(device="cpu"))


def test_a_view_knows_the_free_space_and_surface_it_sees_and_nothing_behind():
    known = known_vertices(GRID, front_view())
    verts = torch.from_numpy(GRID.verts)
    x, y, z = verts.unbind(1)
    # rays well inside the front face's silhouette (its edges are 0.25 and 0.15 away)
    on_face = (x.abs() < 0.25) & (y.abs() < 0.15)
    in_front = on_face & (z > FACE_Z)
    behind = on_face & (z < FACE_Z - (TOLERANCE_STEPS + 0.5) * GRID.spacing)
    assert in_front.sum() > 20 and behind.sum() > 50
    assert known[in_front].all()
    assert not known[behind].any()
    # the tolerance: a grid cell (two lattice steps) behind the surface still counts as on it
    near = on_face & (z < FACE_Z) & (z > FACE_Z - 0.9 * TOLERANCE_STEPS * GRID.spacing)
    assert near.any() and known[near].all()
    # rays that miss the box (their x at the front face is beyond its edge) see free space
    at_face = x.abs() * (2.5 - FACE_Z) / (2.5 - z)
    beside = (at_face > 0.32) & (at_face < 0.5)
    assert beside.sum() > 50 and known[beside].all()


def test_what_the_image_does_not_cover_is_unknown():
    narrow = known_vertices(GRID, front_view(fov_deg=8.0))  # sees |x|, |y| < ~0.16 at z = 0.25
    x, y, z = torch.from_numpy(GRID.verts).unbind(1)
    outside = (x.abs() > 0.3) & (z > FACE_Z)  # free space, but outside the image
    assert outside.any() and not narrow[outside].any()
    assert narrow[(x.abs() < 0.1) & (y.abs() < 0.1) & (z > FACE_Z)].all()


def test_the_condition_holds_the_fit_state_at_the_known_vertices():
    view = front_view()
    sdf = torch.where(torch.rand(GRID.num_verts) < 0.5, -1.0, 1.0)
    fit = FitResult(sdf, torch.rand(GRID.num_verts, 3) - 0.5, float("nan"), float("nan"))
    condition = view_condition(GRID, view, fit, free_last=3)
    np.testing.assert_array_equal(condition.known, torch.cat([sdf[:, None], fit.deform], 1))
    np.testing.assert_array_equal(condition.mask[:, 0], known_vertices(GRID, view))
    assert condition.known.dtype == np.float32 and condition.mask.dtype == bool
    assert condition.mask.shape == (GRID.num_verts, 1) and condition.free_last == 3
    assert view_condition(GRID, view, fit).free_last == 0  # held to the end unless asked


def complete(run, condition: Condition, n: int = 3, **options):
    pipeline = run_pipeline(run, steps=4, batch=2, cleanup=None, **options)
    return list(pipeline.generate(range(n), condition=condition))


def tiny_condition(run, free_last: int = 0) -> Condition:
    """Half the vertices known, with a ±1 SDF (outside at the grid's hull) and offsets as a
    fit gives them."""
    grid = load_checkpoint(run, "cpu").grid
    generator = torch.Generator().manual_seed(0)
    inside = torch.rand(grid.num_verts, generator=generator) < 0.4
    sdf = close_at_hull(grid, torch.where(inside, -1.0, 1.0))
    deform = torch.rand(grid.num_verts, 3, generator=generator) - 0.5
    mask = torch.rand(grid.num_verts, 1, generator=generator) < 0.5
    return Condition(torch.cat([sdf[:, None], deform], 1).numpy(), mask.numpy(), free_last)


def test_known_entries_end_exactly_at_their_input_and_seeds_change_only_the_rest(tiny_unet_run):
    condition = tiny_condition(tiny_unet_run)
    known = np.broadcast_to(condition.mask, condition.known.shape)
    for refine in (True, False):
        samples = complete(tiny_unet_run, condition, refine=refine)
        for s in samples:
            np.testing.assert_array_equal(s.x[known], condition.known[known])
            assert set(np.unique(s.x[:, 0]).tolist()) <= {-1.0, 1.0}
        for a, b in ((0, 1), (0, 2), (1, 2)):  # within a batch and across batches
            changed = samples[a].x != samples[b].x
            assert changed.any() and not changed[known].any()


def test_free_last_lets_the_known_entries_move(tiny_unet_run):
    condition = tiny_condition(tiny_unet_run, free_last=2)
    known = np.broadcast_to(condition.mask, condition.known.shape)
    (held,) = complete(tiny_unet_run, tiny_condition(tiny_unet_run), n=1)
    (freed,) = complete(tiny_unet_run, condition, n=1)
    moved = freed.x[known] != condition.known[known]
    assert moved.any()
    np.testing.assert_array_equal(held.x[known], condition.known[known])
