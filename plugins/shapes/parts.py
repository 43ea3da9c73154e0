"""Parts and conventions shared by the procedural shape families (one family per module).

Each family is ``factory(rng) -> (trimesh.Trimesh, params)``. A shape is a plain
concatenation of closed, outward-wound parts (boxes, cylinders, bars, revolved profiles,
swept tubes) that may overlap; parts share no vertices, so each stays its own watertight
component. Shapes are built Z-up in model units (a chair is about 1 tall), then turned Y-up
(ShapeNet's convention: +Y up, the front of a chair faces +Z) and normalised like
:func:`mdcore.geometry.mesh_io.normalize` into [-0.45, 0.45]^3.

Every random number comes from ``rng`` and is rounded to 4 decimals before use, so ``params``
(lengths in model units; names ending in ``_fraction`` are ratios) describe the mesh exactly
and a seed reproduces it byte for byte. Thin parts are at least
``MIN_THICKNESS`` of the shape's nominal longest side, so a 64^3 grid resolves them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import trimesh

#: round parts: segments around a circle
SECTIONS = 24
#: thinnest part, as a fraction of the nominal longest side (a 64^3 cell is ~1.7% of 0.9)
MIN_THICKNESS = 0.022

# Z-up model frame -> Y-up output: (x, y, z) -> (x, z, -y), a proper rotation (keeps winding)
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class Params:
    """Draws from ``rng`` and records every value under its name."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.values: dict[str, Any] = {}

    def uniform(self, name: str, lo: float, hi: float) -> float:
        value = round(float(self.rng.uniform(lo, hi)), 4)
        self.values[name] = value
        return value

    def integer(self, name: str, lo: int, hi: int) -> int:
        """An integer in [lo, hi], both included."""
        value = int(self.rng.integers(lo, hi + 1))
        self.values[name] = value
        return value

    def choice(self, name: str, options: Sequence[str], p: Sequence[float] | None = None) -> str:
        value = options[int(self.rng.choice(len(options), p=p))]
        self.values[name] = value
        return value

    def flag(self, name: str, probability: float) -> bool:
        value = bool(self.rng.random() < probability)
        self.values[name] = value
        return value


def box(lo: Sequence[float], hi: Sequence[float]) -> trimesh.Trimesh:
    import trimesh

    return trimesh.creation.box(bounds=np.array([lo, hi], dtype=np.float64))


def bar(p0: Sequence[float], p1: Sequence[float], thickness: float, round_: bool):
    """A round or square bar of width ``thickness`` from ``p0`` to ``p1``."""
    import trimesh

    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    if round_:
        return trimesh.creation.cylinder(
            radius=thickness / 2, segment=np.stack([p0, p1]), sections=SECTIONS
        )
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    transform = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis / length)
    transform[:3, 3] = (p0 + p1) / 2
    return trimesh.creation.box(extents=[thickness, thickness, length], transform=transform)


def disc(radius: float, z0: float, z1: float, x: float = 0.0, y: float = 0.0):
    """A vertical cylinder of ``radius`` from ``z0`` to ``z1`` about (x, y)."""
    return bar([x, y, z0], [x, y, z1], 2 * radius, True)


def outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def revolved(profile: Sequence[Sequence[float]], z_offset: float = 0.0, x: float = 0.0):
    """Revolve a closed (r, z) profile about the vertical axis through (x, 0).

    A profile that starts and ends on the axis makes a solid; one that starts off the axis
    is closed back to its first point and makes a shell.
    """
    import trimesh

    points = np.asarray(profile, dtype=np.float64)
    if points[0, 0] > 0:
        points = np.concatenate([points, points[:1]])
    transform = np.eye(4)
    transform[:3, 3] = [x, 0.0, z_offset]
    return outward(trimesh.creation.revolve(points, sections=SECTIONS, transform=transform))


def arc_tube(
    center: Sequence[float],
    radius: float,
    tube: float,
    start: float,
    stop: float,
    width: float | None = None,
    arcs: int = 16,
):
    """A tube swept along an arc in the xz plane, ends capped flat: a partial torus.

    The arc is centred at ``center`` with ``radius``, from angle ``start`` to ``stop``
    (radians, 0 along +x, pi/2 along +z). The tube's cross-section is an ellipse with
    half-axis ``tube`` in the arc's plane and ``width`` (default ``tube``) across it.
    """
    import trimesh

    ring = SECTIONS // 2
    phi = np.linspace(start, stop, arcs + 1)[:, None]
    theta = np.linspace(0.0, 2 * np.pi, ring, endpoint=False)[None, :]
    spoke = radius + tube * np.cos(theta)  # distance from the arc centre in the xz plane
    x, z = spoke * np.cos(phi), spoke * np.sin(phi)  # [arcs + 1, ring]
    y = np.broadcast_to((tube if width is None else width) * np.sin(theta), x.shape)
    verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    ends = np.array([[radius * math.cos(a), 0.0, radius * math.sin(a)] for a in (start, stop)])
    verts = np.concatenate([verts, ends]) + np.asarray(center, dtype=np.float64)

    i, k = np.meshgrid(np.arange(arcs), np.arange(ring), indexing="ij")
    a = i * ring + k
    b = (i + 1) * ring + k
    c = (i + 1) * ring + (k + 1) % ring
    d = i * ring + (k + 1) % ring
    side = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    first, last = len(verts) - 2, len(verts) - 1
    k = np.arange(ring)
    cap0 = np.stack([np.full(ring, first), k, (k + 1) % ring], -1)
    cap1 = np.stack([np.full(ring, last), arcs * ring + (k + 1) % ring, arcs * ring + k], -1)
    faces = np.concatenate([side, cap0, cap1])
    return outward(trimesh.Trimesh(vertices=verts, faces=faces, process=False))


def sphere(center: Sequence[float], radius: float, subdivisions: int = 2):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    sphere.apply_translation(center)
    return sphere


def assemble(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Concatenate the parts (no vertex merging), turn Y-up and normalise."""
    import trimesh

    from mdcore.geometry.mesh_io import normalize

    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    verts = np.concatenate([np.asarray(p.vertices) for p in parts]) @ Z_UP_TO_Y_UP.T
    faces = np.concatenate([np.asarray(p.faces) + o for p, o in zip(parts, offsets, strict=True)])
    mesh, _, _ = normalize(trimesh.Trimesh(vertices=verts, faces=faces, process=False))
    return mesh


def tilt_about_x(parts: list[trimesh.Trimesh], angle: float, pivot: Sequence[float]) -> None:
    """Rotate ``parts`` in place about the x axis through ``pivot``; positive tips +z to +y."""
    import trimesh

    rotation = trimesh.transformations.rotation_matrix(-angle, [1.0, 0.0, 0.0], point=pivot)
    for part in parts:
        part.apply_transform(rotation)
