"""Surfaces closed at the grid's hull.

The tets of a grid fill only part of its cube (the BCC grid's hull is one lattice step inside
[-0.5, 0.5]^3 on some faces), so a surface that reaches the hull has no tets to close in and
comes out open there. Holding every hull vertex outside (SDF >= 0, which marching tets
counts outside) makes every extracted surface closed: a shape that reaches the hull is capped
by it instead of cut open. Fits, samples and records are extracted so.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mdcore.geometry.tetgrid import TetGrid


def close_at_hull(grid: TetGrid, sdf: Any) -> Any:
    """``sdf`` [..., V] (numpy or torch) with each hull vertex's value made ``|sdf|``: outside,
    and as far outside as it was inside (a fit's gradient still reaches it)."""
    if isinstance(sdf, np.ndarray):
        return np.where(grid.hull_vertices(), np.abs(sdf), sdf)
    import torch

    return torch.where(hull_mask(grid, sdf.device), sdf.abs(), sdf)


def hull_mask(grid: TetGrid, device: Any) -> Any:
    """[V] torch bool on ``device``: :meth:`TetGrid.hull_vertices`, cached per device."""
    import torch

    return grid.memo(
        ("hull_vertices", str(device)),
        lambda: torch.from_numpy(grid.hull_vertices()).to(device),
    )
