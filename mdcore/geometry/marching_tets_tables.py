"""The marching-tetrahedra case tables, in numpy: one copy shared by every extractor.

A tet's case is its 4-bit inside pattern ``sum(inside_i << i)``. Each case lists up to two
triangles by tet-local edge (see ``TET_EDGE_PAIRS``), wound counter-clockwise seen from
outside (sdf > 0 is outside).
"""

from __future__ import annotations

import numpy as np

from mdcore.geometry.tetgrid import TET_EDGE_PAIRS

# corners of a positively oriented reference tet: the edge from corner 0 to i is axis i - 1
_REFERENCE_TET = np.array(
    ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), dtype=np.float64
)


def _local_edge(a: int, b: int) -> int:
    return TET_EDGE_PAIRS.index((min(a, b), max(a, b)))


def _outward(polygon: list[int], inside: list[bool]) -> list[int]:
    """``polygon`` (local edges in cyclic order) wound so its normal points outside.

    On the reference tet, an sdf of -1 inside and +1 outside is linear with gradient
    ``(s1 - s0, s2 - s0, s3 - s0)``, which points outside; any positively oriented tet is an
    orientation-preserving affine image of it, so the winding carries over.
    """
    sign = [-1.0 if flag else 1.0 for flag in inside]
    gradient = np.array([sign[1] - sign[0], sign[2] - sign[0], sign[3] - sign[0]])
    points = [_REFERENCE_TET[list(TET_EDGE_PAIRS[e])].mean(0) for e in polygon]
    normal = np.cross(points[1] - points[0], points[2] - points[0])
    return polygon if float(normal @ gradient) > 0 else polygon[::-1]


def _case_tables() -> tuple[np.ndarray, np.ndarray]:
    """``triangles`` [16, 6] local edges of up to two triangles (a lone triangle is repeated,
    so every entry names a crossing edge) and ``count`` [16] triangles per case."""
    triangles = np.zeros((16, 6), dtype=np.int64)
    count = np.zeros(16, dtype=np.int64)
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
        triangles[case] = fan
        count[case] = len(polygon) - 2
    return triangles, count


CASE_TRIANGLES, CASE_COUNT = _case_tables()
CASE_TRIANGLES.flags.writeable = False
CASE_COUNT.flags.writeable = False

#: [16, 2] which of a case's two triangle slots are real
CASE_KEEP = np.stack([CASE_COUNT > 0, CASE_COUNT > 1], axis=1)
CASE_KEEP.flags.writeable = False
