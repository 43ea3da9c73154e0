"""One depth image as a fitting target: the first step of single-view completion.

The one-view fit matches that view's depth and silhouette alone (one layer, no chamfer: the
rest of the shape is unseen), starting from a shell :data:`SHELL_STEPS` lattice steps thick
behind the visible surface. The view is a :class:`~mdcore.fit.depth_view.DepthView`, its
camera from ``camera.json`` (:class:`~mdcore.fit.view_camera.ViewCamera`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import torch

from mdcore.fit.config import FitConfig
from mdcore.fit.depth_view import DepthView, behind_surface
from mdcore.fit.fitter import FitResult, Fitter
from mdcore.fit.targets import Target, Views
from mdcore.geometry.tetgrid import TetGrid

#: thickness of the starting shell behind the visible surface, in lattice steps: the widest
#: gap between the BCC lattice's planes is sqrt(2) steps, so every ray crosses a vertex in it
SHELL_STEPS = 2.0


def view_target(view: DepthView, grid: TetGrid, device: torch.device) -> Target:
    """The fitting target of one depth image: its depth and silhouette, with the starting SDF
    a shell :data:`SHELL_STEPS` lattice steps thick behind the seen surface (in lattice
    steps, clamped to [-1, 1] as the winding-number start)."""
    view = DepthView(view.camera, view.depth.to(device), view.mask.to(device))
    behind = behind_surface(view, grid.tensors(device).verts) / grid.spacing
    half = SHELL_STEPS / 2
    sdf = ((behind - half).abs() - half).clamp(-1.0, 1.0)
    views = Views(
        view.camera.cameras(device),
        view.depth[None, None],
        view.mask[None, None].float(),
    )
    return Target(mesh=None, points=None, views=views, sdf=sdf)


def fit_view(
    view: DepthView,
    grid: TetGrid,
    config: FitConfig,
    device: torch.device,
    *,
    renderer,
    extractor,
    on_step: Callable[[], None] | None = None,
) -> FitResult:
    """Fit ``grid`` to the one view (both passes of ``config``, on that view alone); the
    result's chamfer is NaN: there is no whole surface to measure against.

    :param renderer: object with ``render(meshes, cameras, size, layers) -> RenderOutput``.
    :param extractor: object with ``extract(grid, sdf, positions) -> list[Mesh]``.
    :param on_step: called after every optimisation step.
    """
    fitter = Fitter(grid, extractor, renderer, replace(config, views=1), device)
    return fitter.fit([view_target(view, grid, fitter.device)], on_step)[0]
