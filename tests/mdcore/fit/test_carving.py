"""The signs the views give grid vertices (mdcore.fit.carving) against closed forms."""

from __future__ import annotations

import pytest
import torch
import trimesh

from mdcore import get
from mdcore.fit.carving import MARGIN_STEPS, sign_loss, view_signs
from mdcore.fit.config import fit_config
from mdcore.fit.fitter import Fitter
from mdcore.fit.targets import make_target
from mdcore.geometry.mesh import Mesh

CONFIG = fit_config("default", image_size=96)


def signs_of(mesh: trimesh.Trimesh, resolution: int = 24, config=CONFIG):
    grid = get("grid", "bcc")(resolution=resolution)
    fitter = Fitter(
        grid,
        get("extractor", "marching-tets")(),
        get("renderer", "torch")(device="cpu"),
        config,
        torch.device("cpu"),
    )
    target = make_target(Mesh.from_trimesh(mesh), config, torch.device("cpu"))
    bank = fitter._view_bank([target], torch.Generator().manual_seed(0))
    verts = grid.tensors().verts
    return grid, verts, view_signs(verts, bank, grid.spacing)[0]


def test_a_sphere_never_gets_a_wrong_sign_and_most_vertices_are_decided():
    radius = 0.3
    grid, verts, signs = signs_of(trimesh.creation.icosphere(4, radius=radius))
    distance = verts.norm(dim=1) - radius  # signed, outside positive (the icosphere is a bit
    # inside the sphere: its faces are chords, at most 0.2% of the radius here)
    far = distance.abs() > 2 * MARGIN_STEPS * grid.spacing
    assert bool(((signs * distance) >= 0).all())  # never the wrong side
    assert bool((signs[far] != 0).all())  # 24 views decide every vertex two margins away
    assert int((signs < 0).sum()) > 0 and int((signs > 0).sum()) > 0


def test_vertices_within_the_margin_of_a_thin_plate_stay_undecided():
    # Pass 1 must be free to turn the vertices next to a part thinner than a lattice step
    # inside, or the part has no inside vertex and vanishes.
    plate = trimesh.creation.box([0.6, 0.01, 0.5])
    grid, verts, signs = signs_of(plate)
    half = torch.tensor([0.3, 0.005, 0.25])
    distance = (verts.abs() - half).clamp_min(0).norm(dim=1)  # to the box, 0 inside
    near = distance < MARGIN_STEPS * grid.spacing
    assert int(near.sum()) > 50
    assert bool((signs[near] == 0).all())
    assert bool((signs[distance > 2 * MARGIN_STEPS * grid.spacing] > 0).all())
    assert not bool((signs < 0).any())  # nothing is a whole margin inside a thin plate


@pytest.mark.parametrize("layers", [1, 2])
def test_one_layer_of_depth_gives_free_space_only(layers):
    views_config = fit_config("default", image_size=64)
    grid = get("grid", "bcc")(resolution=16)
    renderer = get("renderer", "torch")(device="cpu")
    fitter = Fitter(
        grid, get("extractor", "marching-tets")(), renderer, views_config, torch.device("cpu")
    )
    target = make_target(
        Mesh.from_trimesh(trimesh.creation.icosphere(3, radius=0.35)),
        views_config,
        torch.device("cpu"),
    )
    bank = fitter._view_bank([target], torch.Generator().manual_seed(0))
    bank.depth, bank.mask = bank.depth[:, :, :layers], bank.mask[:, :, :layers]
    signs = view_signs(grid.tensors().verts, bank, grid.spacing)
    assert bool((signs > 0).any())
    assert bool((signs < 0).any()) == (layers == 2)


def test_sign_loss_pulls_only_decided_vertices_of_the_wrong_sign():
    sdf = torch.tensor([[0.3, -0.2, 0.5, -0.4, 0.1]], requires_grad=True)
    signs = torch.tensor([[1.0, 1.0, -1.0, -1.0, 0.0]])
    loss = sign_loss(sdf, signs)
    loss.backward()
    assert float(loss.detach()) == pytest.approx(0.2 + 0.5)
    assert sdf.grad.tolist() == [[0.0, -1.0, 1.0, 0.0, 0.0]]
    assert float(sign_loss(torch.tensor([[0.3, 0.2, -0.5]]), torch.tensor([[1.0, 1.0, -1.0]]))) == 0
