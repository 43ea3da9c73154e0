"""B meshes of unequal sizes as one vertex and one face list with offsets (PyTorch3D's
packed form): what batched renderers and samplers index without a loop over meshes."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mdcore.errors import MdError
from mdcore.geometry.mesh import Mesh


@dataclass(eq=False)
class PackedMeshes:
    """B meshes concatenated into one vertex and one face list (face indices offset).

    :ivar verts: [V, 3] all vertices.
    :ivar faces: [F, 3] int64 indices into ``verts``.
    :ivar face_mesh: [F] int64 mesh of each face.
    :ivar vert_offsets: B + 1 vertex offsets (host ints).
    :ivar face_offsets: [B + 1] int64 face offsets.
    """

    verts: torch.Tensor
    faces: torch.Tensor
    face_mesh: torch.Tensor
    vert_offsets: list[int]
    face_offsets: torch.Tensor

    @property
    def num_meshes(self) -> int:
        return len(self.vert_offsets) - 1

    @property
    def vert_mesh(self) -> torch.Tensor:
        """[V] int64 mesh of each vertex."""
        return mesh_index(self.vert_offsets, self.verts.device)


def pack_meshes(meshes: Sequence[Mesh], device: torch.device | str | None = None) -> PackedMeshes:
    """Concatenate ``meshes`` (vertices keep their autograd history)."""
    if not meshes:
        raise MdError("nothing to render: pass at least one mesh")
    device = torch.device(device) if device is not None else meshes[0].verts.device
    dtype = meshes[0].verts.dtype if meshes[0].verts.is_floating_point() else torch.float32
    vert_offsets, face_offsets = [0], [0]
    for mesh in meshes:
        vert_offsets.append(vert_offsets[-1] + mesh.num_verts)
        face_offsets.append(face_offsets[-1] + mesh.num_faces)
    # the offsets and mesh ids of all faces at once: launches per batch, not per mesh
    face_mesh = mesh_index(face_offsets, device)
    starts = host_ints(vert_offsets[:-1], device)
    faces = torch.cat([mesh.faces.to(device=device, dtype=torch.int64) for mesh in meshes])
    return PackedMeshes(
        torch.cat([mesh.verts.to(device=device, dtype=dtype) for mesh in meshes]).reshape(-1, 3),
        faces.reshape(-1, 3) + starts[face_mesh, None],
        face_mesh,
        vert_offsets,
        host_ints(face_offsets, device),
    )


def mesh_index(offsets: Sequence[int], device: torch.device) -> torch.Tensor:
    """[offsets[-1]] int64: which of the ``len(offsets) - 1`` meshes each packed element
    (vertex or face) belongs to, from the host offsets."""
    return torch.repeat_interleave(
        torch.arange(len(offsets) - 1, device=device),
        host_ints(offsets, device).diff(),
        output_size=offsets[-1],
    )


def host_ints(values: Sequence[int], device: torch.device) -> torch.Tensor:
    """int64 tensor of host ``values`` on ``device``, copied without waiting for the device
    (a blocking copy would stall the host until the device has drained its queue)."""
    return torch.tensor(values, dtype=torch.int64).to(device, non_blocking=True)
