"""Single-view shape completion, as MeshDiffusion: a one-view fit fixes the grid entries the
view determines, and the generation loop fills in the rest by replacement.

A grid vertex is known when the view sees it: inside the image and in front of the seen
surface, or on it within one grid cell (:data:`TOLERANCE_STEPS` lattice steps): free space
and the visible surface. It is unknown farther behind the seen surface (occluded) and
outside the image or the camera's depth range. Known vertices take the one-view fit's
state: SDF ±1 (as the training records) and its offsets.
"""

from __future__ import annotations

import torch

from mdcore.diffusion.sampling import Condition
from mdcore.fit.fitter import FitResult
from mdcore.fit.one_view import DepthView, behind_surface
from mdcore.geometry.tetgrid import TetGrid

#: how far behind the seen surface a vertex still counts as on it, in lattice steps: one
#: cubic cell of the BCC lattice, as thick as the one-view fit's starting shell. One step
#: left visible parts as thin as the shell to the model, which opened holes in them (five
#: held-out chairs at R=16: chamfer to the whole chair 4.2e-3 with two steps, 5.6e-3 with one)
TOLERANCE_STEPS = 2.0


def known_vertices(grid: TetGrid, view: DepthView) -> torch.Tensor:
    """[V] bool: the grid vertices (at rest) that ``view`` determines (see the module)."""
    behind = behind_surface(view, grid.tensors("cpu").verts)
    return behind <= TOLERANCE_STEPS * grid.spacing


def view_condition(
    grid: TetGrid, view: DepthView, fit: FitResult, *, free_last: int = 0
) -> Condition:
    """What every completion holds: the one-view fit's state [V, 4] at the vertices the view
    determines; ``free_last`` frees them for the first pass's last steps."""
    known = torch.cat([fit.sdf[:, None], fit.deform], dim=1).float()
    return Condition(known, known_vertices(grid, view)[:, None], free_last)
