"""A smoothness term for fitted surfaces: the angle between the normals of faces that share
an edge. The image and chamfer terms pin surface points, not normals, so without it flat
parts of a fit come out bumpy (normal consistency 0.84-0.91 on chairs, docs/fitting.md)."""

from __future__ import annotations

import torch

from mdcore.geometry.mesh import Mesh


def adjacent_faces(faces: torch.Tensor, num_verts: int) -> torch.Tensor:
    """Pairs of faces that share an edge.

    :param faces: [F, 3] int64.
    :param num_verts: the mesh's vertex count (edge keys are ``a * num_verts + b``).
    :returns: [P, 2] int64 face indices; an edge of k faces gives k - 1 pairs (each face
        with the next one around the sorted edge list).
    """
    edges = faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2).sort(dim=1).values
    keys = edges[:, 0] * num_verts + edges[:, 1]
    keys, order = keys.sort()
    same = keys[1:] == keys[:-1]
    face = order // 3
    return torch.stack([face[:-1][same], face[1:][same]], dim=1)


def normal_smoothness(mesh: Mesh) -> torch.Tensor:
    """Mean ``1 - cos`` of the angle between the normals of edge-adjacent faces (0 for a
    plane; a consistently oriented closed mesh: in [0, 2]).

    :returns: scalar, differentiable in ``mesh.verts``; 0 for a mesh without adjacent faces.
    """
    pairs = adjacent_faces(mesh.faces, mesh.num_verts)
    if pairs.shape[0] == 0:
        return mesh.verts.new_zeros(())
    corners = mesh.verts[mesh.faces]  # [F, 3, 3]
    normals = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = normals / normals.norm(dim=1, keepdim=True).clamp_min(1e-12)
    return (1.0 - (normals[pairs[:, 0]] * normals[pairs[:, 1]]).sum(dim=1)).mean()
