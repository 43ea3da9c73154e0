"""The one-view fit (mdcore.fit.one_view): a grid fitted to one depth image alone."""

from __future__ import annotations

import math

import torch
import trimesh

from mdcore import get
from mdcore.fit.config import fit_config
from mdcore.fit.depth_view import render_view
from mdcore.fit.fitter import Fitter
from mdcore.fit.one_view import fit_view
from mdcore.fit.view_camera import ViewCamera
from mdcore.geometry.mesh import Mesh

RENDERER = get("renderer", "torch")(device="cpu")
EXTRACTOR = get("extractor", "marching-tets")()


def box() -> Mesh:
    """x in [-0.3, 0.3], y in [-0.2, 0.2], z in [-0.25, 0.25]."""
    return Mesh.from_trimesh(trimesh.creation.box([0.6, 0.4, 0.5]))


def test_the_one_view_fit_reproduces_its_view():
    grid = get("grid", "bcc")(resolution=16)
    view = render_view(box(), ViewCamera.orbit(1, size=64), RENDERER)
    config = fit_config("fast", iters_sdf=20, iters_offsets=30)
    cpu = torch.device("cpu")
    result = fit_view(view, grid, config, cpu, renderer=RENDERER, extractor=EXTRACTOR)
    assert math.isnan(result.chamfer) and set(result.losses) == {"depth", "mask"}
    assert set(result.sdf.unique().tolist()) == {-1.0, 1.0}
    fitter = Fitter(grid, EXTRACTOR, RENDERER, config, cpu)
    (mesh,) = fitter.extract(result.sdf[None], result.deform[None])
    again = render_view(mesh, view.camera, RENDERER)
    both = again.mask & view.mask
    assert float(both.sum() / (again.mask | view.mask).sum()) > 0.95  # silhouette IoU
    assert float((again.depth - view.depth).abs()[both].mean()) < 0.3 * grid.spacing
