"""Whether a generated mesh is a valid sample, the way a person counts failed samples.

A mesh is valid when it fails none of three checks (:data:`FAILURES`):

* ``open``: not watertight, some edge not shared by exactly two faces (trimesh's
  ``is_watertight``, on the mesh as read: vertices at one position merged);
* ``fragmented``: no single connected component (faces joined through shared edges) holds
  :data:`MAIN_SHARE` of the surface area;
* ``outside``: some vertex a face uses lies outside the grid's hull, [-0.5, 0.5]^3 (md's
  grids span it: the bcc grid's rest positions are ``site * spacing - 0.5``, docs/geometry.md;
  an offset can push a boundary vertex out by up to ``deform_scale`` lattice steps, and a
  surface out there met the grid's edge).

The checks read the mesh in its file's coordinates, not normalised: md sample writes meshes in
the grid's frame, so the hull check means something only for such meshes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh

from mdcore.eval.bootstrap import Interval, share_interval
from mdcore.geometry.mesh import Mesh

#: the failure kinds, in the order md eval lists them
FAILURES = ("open", "fragmented", "outside")

#: the share of the surface area the largest connected component must hold
MAIN_SHARE = 0.95

#: the grid's hull: every coordinate within this of 0
HULL = 0.5

#: slack on the hull for float rounding of vertices computed on its faces (float32 steps
#: near 0.5 are 3e-8)
HULL_SLACK = 1e-6


def failures(mesh: Mesh) -> tuple[str, ...]:
    """The :data:`FAILURES` kinds ``mesh`` has, in that order; empty: a valid sample."""
    shape = mesh.to_trimesh()
    found = []
    if not shape.is_watertight:
        found.append("open")
    if main_component_share(shape) < MAIN_SHARE:
        found.append("fragmented")
    if np.abs(shape.vertices[np.unique(shape.faces)]).max() > HULL + HULL_SLACK:
        found.append("outside")
    return tuple(found)


def main_component_share(shape: trimesh.Trimesh) -> float:
    """The share (0..1) of the surface area in the largest connected component, components
    joined through shared edges (a mesh of zero area: 0)."""
    labels = trimesh.graph.connected_component_labels(
        shape.face_adjacency, node_count=len(shape.faces)
    )
    area = np.bincount(labels, weights=shape.area_faces)
    total = area.sum()
    return float(area.max() / total) if total > 0 else 0.0


@dataclass(frozen=True)
class ValidShare:
    """How many meshes of a set are valid, the share with its bootstrap interval, and how
    many fail each check (a mesh may fail several).

    :ivar count: valid meshes. :ivar total: meshes checked.
    :ivar share: the valid share (0..1), its interval over the meshes.
    :ivar failed: kind -> meshes failing it, every kind of :data:`FAILURES`.
    """

    count: int
    total: int
    share: Interval
    failed: dict[str, int]


def valid_share(found: Sequence[tuple[str, ...]], replicates: int, seed: int) -> ValidShare:
    """The :class:`ValidShare` of meshes whose :func:`failures` are ``found`` (one tuple a
    mesh), the interval from ``replicates`` resamplings of the meshes seeded with ``seed``."""
    valid = [not kinds for kinds in found]
    return ValidShare(
        count=sum(valid),
        total=len(found),
        share=share_interval(valid, replicates, seed),
        failed={kind: sum(kind in kinds for kinds in found) for kind in FAILURES},
    )
