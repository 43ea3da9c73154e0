"""What every surface extractor shares: input checks, the one differentiable step
(the crossing interpolation) and splitting a batch into meshes."""

from __future__ import annotations

import torch

from mdcore.errors import MdError
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TetGrid


def check_inputs(grid: TetGrid, sdf: torch.Tensor, positions: torch.Tensor) -> None:
    """Raise :class:`MdError` unless ``sdf`` is [B, V] and ``positions`` [B, V, 3] alike."""
    v = grid.num_verts
    if sdf.dim() != 2 or sdf.shape[1] != v:
        raise MdError(f"sdf must be [B, {v}] for grid {grid.key}, got {list(sdf.shape)}")
    if tuple(positions.shape) != (sdf.shape[0], v, 3):
        raise MdError(
            f"positions must be [{sdf.shape[0]}, {v}, 3] to match sdf on grid {grid.key}, "
            f"got {list(positions.shape)}"
        )
    if positions.device != sdf.device:
        raise MdError(f"sdf is on {sdf.device} but positions on {positions.device}; move one")


def interpolate_crossings(
    edges: torch.Tensor, sdf: torch.Tensor, positions: torch.Tensor, crossing: torch.Tensor
) -> torch.Tensor:
    """The surface point on each crossing edge, differentiable w.r.t. sdf and positions.

    :param edges: [E, 2] grid edges.
    :param sdf: [B, V]; :param positions: [B, V, 3].
    :param crossing: [N] crossing edges as ``b * E + e``, batch-major.
    :returns: [N, 3] ``(v_a s_b - v_b s_a) / (s_b - s_a)``.
    """
    b, v = sdf.shape
    e = edges.shape[0]
    ends = edges[crossing] if b == 1 else edges[crossing % e] + (crossing // e * v).unsqueeze(1)
    s = sdf.reshape(-1)[ends]  # [N, 2]
    p = positions.reshape(-1, 3)[ends]  # [N, 2, 3]
    s_a, s_b = s[:, :1], s[:, 1:]
    return (p[:, 0] * s_b - p[:, 1] * s_a) / (s_b - s_a)


def split_meshes(
    verts: torch.Tensor,
    faces: torch.Tensor,
    tet_index: torch.Tensor,
    vert_counts: list[int],
    face_counts: list[int],
) -> list[Mesh]:
    """One :class:`Mesh` per batch entry from batch-major concatenated parts.

    :param verts: [N, 3]; :param faces: [F, 3] indices local to each entry; :param tet_index: [F].
    :param vert_counts: B vertex counts; :param face_counts: B face counts.
    """
    parts = zip(
        verts.split(vert_counts),
        faces.split(face_counts),
        tet_index.split(face_counts),
        strict=True,
    )
    return [Mesh(v, f, t) for v, f, t in parts]
