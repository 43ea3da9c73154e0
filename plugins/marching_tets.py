"""Marching tetrahedra in torch, on precomputed grid tables.

Per call the only work is: a sign per vertex, a 4-bit inside pattern per tet, the tets that
straddle the surface, their triangles from a 16-case table, a prefix sum over the grid's
unique edges that numbers the crossing edges (one welded vertex each), and the interpolation
``(v_a s_b - v_b s_a) / (s_b - s_a)`` along each crossing edge — the only differentiable step.

Conventions: sdf > 0 is outside and sdf == 0 counts as outside, so a crossing edge always has
``s_a < 0 <= s_b`` (or the reverse) and a non-zero denominator. Faces are wound
counter-clockwise seen from outside.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import torch

from mdcore import hookimpl
from mdcore.errors import MdError
from mdcore.mesh import Mesh
from mdcore.tetgrid import TET_EDGE_PAIRS, TetGrid

# corners of a positively oriented reference tet: the edge from corner 0 to i is axis i - 1
_REFERENCE_TET = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def _local_edge(a: int, b: int) -> int:
    return TET_EDGE_PAIRS.index((min(a, b), max(a, b)))


def _outward(polygon: list[int], inside: list[bool]) -> list[int]:
    """``polygon`` (local edges in cyclic order) wound so its normal points outside.

    On the reference tet, an sdf of -1 inside and +1 outside is linear with gradient
    ``(s1 - s0, s2 - s0, s3 - s0)``, which points outside; any positively oriented tet is an
    orientation-preserving affine image of it, so the winding carries over.
    """
    sign = [-1.0 if flag else 1.0 for flag in inside]
    gradient = torch.tensor([sign[1] - sign[0], sign[2] - sign[0], sign[3] - sign[0]])
    corners = torch.tensor(_REFERENCE_TET)
    points = [(corners[TET_EDGE_PAIRS[e][0]] + corners[TET_EDGE_PAIRS[e][1]]) / 2 for e in polygon]
    normal = torch.linalg.cross(points[1] - points[0], points[2] - points[0])
    return polygon if float(normal @ gradient) > 0 else polygon[::-1]


def _case_tables() -> tuple[torch.Tensor, torch.Tensor]:
    """Triangles per inside pattern ``case = sum(inside_i << i)``.

    :returns: ``triangles`` [16, 6] local edge indices of up to two triangles (a lone
        triangle is repeated, so every entry names a crossing edge) and ``count`` [16].
    """
    triangles = torch.zeros(16, 6, dtype=torch.int64)
    count = torch.zeros(16, dtype=torch.int64)
    for case in range(16):
        inside = [bool(case >> i & 1) for i in range(4)]
        ins = [i for i in range(4) if inside[i]]
        outs = [i for i in range(4) if not inside[i]]
        if not ins or not outs:
            continue
        if len(ins) == 2:
            (a, b), (c, d) = ins, outs
            polygon = [_local_edge(a, c), _local_edge(a, d), _local_edge(b, d), _local_edge(b, c)]
        else:
            lone, rest = (ins[0], outs) if len(ins) == 1 else (outs[0], ins)
            polygon = [_local_edge(lone, other) for other in rest]
        polygon = _outward(polygon, inside)
        fan = [polygon[0], polygon[1], polygon[2]]
        fan += [polygon[0], polygon[2], polygon[3]] if len(polygon) == 4 else fan
        triangles[case] = torch.tensor(fan)
        count[case] = len(polygon) - 2
    return triangles, count


CASE_TRIANGLES, CASE_COUNT = _case_tables()

#: [16, 2] which of a case's two triangle slots are real
CASE_KEEP = torch.stack([CASE_COUNT > 0, CASE_COUNT > 1], dim=1)

#: the byte pattern of a tet whose four corners are all inside (read as one int32)
_ALL_INSIDE = 0x01010101


@dataclass(frozen=True)
class GridTables:
    """A grid's tables on one device, laid out for extraction.

    :ivar tets_flat: [T * 4] corner vertices, row-major.
    :ivar tet_edges_flat: [T * 6] edge of each tet-local edge, row-major.
    :ivar edges: [E, 2] edge end vertices.
    :ivar case_triangles: [16, 6] see :func:`_case_tables`.
    :ivar case_keep: [16, 2] bool.
    :ivar case_weights: [4] bit weight of each corner.
    """

    num_verts: int
    num_tets: int
    num_edges: int
    tets_flat: torch.Tensor
    tet_edges_flat: torch.Tensor
    edges: torch.Tensor
    case_triangles: torch.Tensor
    case_keep: torch.Tensor
    case_weights: torch.Tensor


_tables: weakref.WeakKeyDictionary[TetGrid, dict[torch.device, GridTables]] = (
    weakref.WeakKeyDictionary()
)


def grid_tables(grid: TetGrid, device: torch.device) -> GridTables:
    """The grid's extraction tables on ``device``, built once per grid and device."""
    per_device = _tables.setdefault(grid, {})
    tables = per_device.get(device)
    if tables is None:
        tables = GridTables(
            num_verts=grid.num_verts,
            num_tets=grid.num_tets,
            num_edges=int(grid.edges.shape[0]),
            tets_flat=grid.tets.reshape(-1).to(device),
            tet_edges_flat=grid.tet_edges.reshape(-1).to(device),
            edges=grid.edges.to(device),
            case_triangles=CASE_TRIANGLES.to(device),
            case_keep=CASE_KEEP.to(device),
            case_weights=torch.tensor([1, 2, 4, 8], dtype=torch.uint8, device=device),
        )
        per_device[device] = tables
    return tables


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


class MarchingTets:
    """The ``marching-tets`` extractor: batched, vectorised, table driven."""

    def extract(self, grid: TetGrid, sdf: torch.Tensor, positions: torch.Tensor) -> list[Mesh]:
        """Extract the zero level set of each batch entry.

        :param sdf: [B, V] signed distance per vertex, > 0 outside.
        :param positions: [B, V, 3] vertex positions.
        :returns: B meshes; ``verts`` [N, 3], ``faces`` [F, 3] int64 wound outward,
            ``tet_index`` [F] source tet of each face.
        """
        check_inputs(grid, sdf, positions)
        tables = grid_tables(grid, sdf.device)
        batch = sdf.shape[0]
        t_count, e_count = tables.num_tets, tables.num_edges

        # A tet's four inside bytes read as one int32 are 0 (all outside) or 0x01010101 (all
        # inside) exactly when it does not straddle the surface, whatever the byte order.
        inside = (sdf.detach() < 0).view(torch.uint8)
        corners = torch.gather(inside, 1, tables.tets_flat.expand(batch, -1))
        packed = corners.view(torch.int32).view(-1)
        active = torch.nonzero((packed != 0) & (packed != _ALL_INSIDE)).squeeze(1)  # b * T + t
        case = (corners.view(-1, 4)[active] * tables.case_weights).sum(1, dtype=torch.int64)

        tet = active % t_count if batch > 1 else active
        edge = tables.tet_edges_flat[tet.unsqueeze(1) * 6 + tables.case_triangles[case]]
        if batch > 1:
            edge += (active // t_count * e_count).unsqueeze(1)  # [A, 6] as b * E + e

        # Every triangle corner is a crossing edge and every crossing edge is some triangle's
        # corner: marking the corners finds the crossing edges, sorted and each once.
        marked = torch.zeros(batch * e_count, dtype=torch.bool, device=sdf.device)
        marked[edge.view(-1)] = True
        crossing = torch.nonzero(marked).squeeze(1)
        number = torch.arange(crossing.shape[0], device=sdf.device)
        if batch > 1:
            entry_starts = torch.arange(batch + 1, device=sdf.device) * e_count
            starts = torch.searchsorted(crossing, entry_starts)  # [B + 1] first vertex of each
            number -= starts[crossing // e_count]
        # only the crossing entries are ever read, so the rest may stay uninitialised
        vertex_of_edge = torch.empty(batch * e_count, dtype=torch.int64, device=sdf.device)
        vertex_of_edge[crossing] = number

        keep = tables.case_keep[case]  # [A, 2]
        faces = vertex_of_edge[edge].view(-1, 2, 3)[keep]
        tet_index = tet.unsqueeze(1).expand(-1, 2)[keep]
        verts = interpolate_crossings(tables.edges, sdf, positions, crossing)

        if batch == 1:
            return [Mesh(verts, faces, tet_index)]
        face_entry = (active // t_count).unsqueeze(1).expand(-1, 2)[keep]
        # one transfer to the host for all the sizes
        sizes = torch.cat([starts.diff(), torch.bincount(face_entry, minlength=batch)]).tolist()
        return split_meshes(verts, faces, tet_index, sizes[:batch], sizes[batch:])


def marching_tets() -> MarchingTets:
    return MarchingTets()


@hookimpl
def md_register_extractors(register) -> None:
    register(
        "marching-tets",
        marching_tets,
        description="marching tetrahedra in torch on precomputed grid tables (welded mesh)",
    )
