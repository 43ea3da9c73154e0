"""Procedural shape families (chair, table, lamp, mug): the data md ships, no download needed.

Each family is ``factory(rng) -> (trimesh.Trimesh, params)``. A shape is a plain
concatenation of closed, outward-wound parts (boxes, cylinders, bars, revolved profiles,
swept tubes) that may overlap; parts share no vertices, so each stays its own watertight
component. Shapes are built Z-up in model units (a chair is about 1 tall), then turned Y-up
(ShapeNet's convention: +Y up, the front of a chair faces +Z) and normalised like
:func:`mdcore.mesh_io.normalize` into [-0.45, 0.45]^3.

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

from mdcore import hookimpl

if TYPE_CHECKING:
    import trimesh

#: round parts: segments around a circle
SECTIONS = 24
#: thinnest part, as a fraction of the nominal longest side (a 64^3 cell is ~1.7% of 0.9)
MIN_THICKNESS = 0.022

# Z-up model frame -> Y-up output: (x, y, z) -> (x, z, -y), a proper rotation (keeps winding)
_Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


# sampling --------------------------------------------------------------------------------


class _Params:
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


# parts -----------------------------------------------------------------------------------


def _box(lo: Sequence[float], hi: Sequence[float]) -> trimesh.Trimesh:
    import trimesh

    return trimesh.creation.box(bounds=np.array([lo, hi], dtype=np.float64))


def _bar(p0: Sequence[float], p1: Sequence[float], thickness: float, round_: bool):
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


def _disc(radius: float, z0: float, z1: float, x: float = 0.0, y: float = 0.0):
    """A vertical cylinder of ``radius`` from ``z0`` to ``z1`` about (x, y)."""
    return _bar([x, y, z0], [x, y, z1], 2 * radius, True)


def _outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _revolved(profile: Sequence[Sequence[float]], z_offset: float = 0.0, x: float = 0.0):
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
    return _outward(trimesh.creation.revolve(points, sections=SECTIONS, transform=transform))


def _arc_tube(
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
    return _outward(trimesh.Trimesh(vertices=verts, faces=faces, process=False))


def _sphere(center: Sequence[float], radius: float, subdivisions: int = 2):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    sphere.apply_translation(center)
    return sphere


def _assemble(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Concatenate the parts (no vertex merging), turn Y-up and normalise."""
    import trimesh

    from mdcore.mesh_io import normalize

    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    verts = np.concatenate([np.asarray(p.vertices) for p in parts]) @ _Z_UP_TO_Y_UP.T
    faces = np.concatenate([np.asarray(p.faces) + o for p, o in zip(parts, offsets, strict=True)])
    mesh, _, _ = normalize(trimesh.Trimesh(vertices=verts, faces=faces, process=False))
    return mesh


def _tilt_about_x(parts: list[trimesh.Trimesh], angle: float, pivot: Sequence[float]) -> None:
    """Rotate ``parts`` in place about the x axis through ``pivot``; positive tips +z to +y."""
    import trimesh

    rotation = trimesh.transformations.rotation_matrix(-angle, [1.0, 0.0, 0.0], point=pivot)
    for part in parts:
        part.apply_transform(rotation)


# chair -----------------------------------------------------------------------------------


def chair(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """A chair: seat, 4 legs or a pedestal with star feet, a solid/slat/rail back, maybe arms.

    :param rng: the only source of randomness.
    :returns: ``(mesh, params)``, the mesh Y-up in [-0.45, 0.45]^3.
    """
    p = _Params(rng)
    seat_h = p.uniform("seat_height", 0.40, 0.50)
    back_h = p.uniform("back_height", 0.28, 0.50)
    size = seat_h + back_h  # the nominal longest side
    seat_shape = p.choice("seat_shape", ["rect", "round"], p=[0.8, 0.2])
    width = p.uniform("seat_width", 0.40, 0.56)
    depth = width if seat_shape == "round" else p.uniform("seat_depth", 0.38, 0.52)
    seat_t = p.uniform("seat_thickness", 0.03 * size, 0.07 * size)
    seat_bottom = seat_h - seat_t
    parts: list[trimesh.Trimesh] = []
    if seat_shape == "round":
        parts.append(_disc(width / 2, seat_bottom, seat_h))
    else:
        parts.append(_box([-width / 2, -depth / 2, seat_bottom], [width / 2, depth / 2, seat_h]))

    base = p.choice("base", ["legs", "pedestal"], p=[0.7, 0.3])
    if base == "legs":
        parts += _chair_legs(p, size, width, depth, seat_shape, seat_h - seat_t / 2)
    else:
        parts += _pedestal_star(p, size, seat_h - seat_t / 2)

    back_w = (
        width
        if seat_shape == "rect"
        else round(width * p.uniform("back_width_fraction", 0.6, 0.85), 4)
    )
    back_t = p.uniform("back_thickness", MIN_THICKNESS * size, 0.05 * size)
    half_chord = math.sqrt(max((width / 2) ** 2 - (back_w / 2) ** 2, 0.0))
    back_y = (depth / 2 if seat_shape == "rect" else half_chord) - back_t / 2
    tilt = p.uniform("back_tilt", 0.0, 0.3)
    back = _chair_back(p, size, back_w, back_t, back_y, seat_h, seat_t, back_h)
    _tilt_about_x(back, tilt, [0.0, back_y, seat_h])
    parts += back

    if seat_shape == "rect" and p.flag("arms", 0.45):
        parts += _chair_arms(p, size, width, depth, seat_h, seat_t, back_y, tilt)
    return _assemble(parts), p.values


def _chair_legs(
    p: _Params, size: float, width: float, depth: float, seat_shape: str, top_z: float
) -> list[trimesh.Trimesh]:
    style = p.choice("leg_style", ["square", "round"])
    thick = p.uniform("leg_thickness", MIN_THICKNESS * size, 0.05 * size)
    inset = p.uniform("leg_inset", 0.0, 0.04)
    splay = p.uniform("leg_splay", 0.0, 0.04)
    if seat_shape == "round":
        r = width / 2 - inset - thick / 2
        corners = [(r * math.cos(a), r * math.sin(a)) for a in np.pi / 4 + np.pi / 2 * np.arange(4)]
    else:
        x, y = width / 2 - inset - thick / 2, depth / 2 - inset - thick / 2
        corners = [(-x, -y), (x, -y), (x, y), (-x, y)]
    tops, bottoms = [], []
    for cx, cy in corners:
        norm = math.hypot(cx, cy)
        tops.append(np.array([cx, cy, top_z]))
        bottoms.append(np.array([cx + splay * cx / norm, cy + splay * cy / norm, 0.0]))
    parts = [_bar(b, t, thick, style == "round") for b, t in zip(bottoms, tops, strict=True)]

    pattern = p.choice("stretchers", ["none", "h", "box"], p=[0.5, 0.25, 0.25])
    if pattern != "none":
        height = p.uniform("stretcher_height", 0.08, 0.25)
        s_thick = p.uniform("stretcher_thickness", MIN_THICKNESS * size, thick)
        at = [b + (t - b) * (height / top_z) for b, t in zip(bottoms, tops, strict=True)]
        round_ = style == "round"
        sides = [(0, 3), (1, 2)] if pattern == "h" else [(0, 1), (1, 2), (2, 3), (3, 0)]
        parts += [_bar(at[i], at[j], s_thick, round_) for i, j in sides]
        if pattern == "h":
            parts.append(_bar((at[0] + at[3]) / 2, (at[1] + at[2]) / 2, s_thick, round_))
    return parts


def _pedestal_star(p: _Params, size: float, top_z: float) -> list[trimesh.Trimesh]:
    """A gas-lift column on a hub with 4 or 5 radial feet, maybe on casters."""
    column_r = p.uniform("column_radius", 0.02 * size, 0.04 * size)
    feet = p.integer("feet", 4, 5)
    reach = p.uniform("foot_length", 0.22, 0.32)
    foot_t = p.uniform("foot_thickness", 0.025 * size, 0.045 * size)
    lift = p.uniform("caster_height", 0.03, 0.05) if p.flag("casters", 0.5) else 0.0
    foot_z = lift + foot_t / 2
    parts = [
        _disc(column_r, foot_z, top_z),
        _disc(max(1.5 * column_r, foot_t), lift, lift + 1.5 * foot_t),
    ]
    for angle in 2 * np.pi * np.arange(feet) / feet + np.pi / 2:
        end = [reach * math.cos(angle), reach * math.sin(angle), foot_z]
        parts.append(_bar([0.0, 0.0, foot_z], end, foot_t, False))
        if lift:
            parts.append(_disc(0.6 * foot_t, 0.0, foot_z, end[0], end[1]))
    return parts


def _chair_back(
    p: _Params,
    size: float,
    back_w: float,
    back_t: float,
    back_y: float,
    seat_h: float,
    seat_t: float,
    back_h: float,
) -> list[trimesh.Trimesh]:
    """The back, upright; the caller tilts it. It reaches half-way into the seat."""
    style = p.choice("back_style", ["solid", "slats", "rails"], p=[0.4, 0.3, 0.3])
    y0, y1 = back_y - back_t / 2, back_y + back_t / 2
    z0, z1 = seat_h - seat_t / 2, seat_h + back_h
    if style == "solid":
        return [_box([-back_w / 2, y0, z0], [back_w / 2, y1, z1])]
    post = p.uniform("post_width", max(back_t, MIN_THICKNESS * size), 0.06 * size)
    rail = p.uniform("top_rail_height", 0.04 * size, 0.12 * size)
    x_in = back_w / 2 - post
    parts = [
        _box([-back_w / 2, y0, z0], [-x_in, y1, z1]),
        _box([x_in, y0, z0], [back_w / 2, y1, z1]),
        _box([-x_in - post / 2, y0, z1 - rail], [x_in + post / 2, y1, z1]),
    ]
    inner_t = max(0.6 * back_t, MIN_THICKNESS * size)
    ym0, ym1 = back_y - inner_t / 2, back_y + inner_t / 2
    if style == "slats":
        count = p.integer("slats", 2, 5)
        slat_w = p.uniform("slat_width", MIN_THICKNESS * size, 1.2 * x_in / count)
        for cx in np.linspace(-x_in, x_in, count + 2)[1:-1]:
            parts.append(_box([cx - slat_w / 2, ym0, z0], [cx + slat_w / 2, ym1, z1 - rail / 2]))
    else:
        count = p.integer("rails", 1, 3)
        rail_h = p.uniform("rail_height", MIN_THICKNESS * size, 0.06 * size)
        for cz in np.linspace(seat_h, z1 - rail, count + 2)[1:-1]:
            parts.append(
                _box(
                    [-x_in - post / 2, ym0, cz - rail_h / 2],
                    [x_in + post / 2, ym1, cz + rail_h / 2],
                )
            )
    return parts


def _chair_arms(
    p: _Params,
    size: float,
    width: float,
    depth: float,
    seat_h: float,
    seat_t: float,
    back_y: float,
    tilt: float,
) -> list[trimesh.Trimesh]:
    """Two armrests on front posts, running back to the (tilted) back."""
    height = p.uniform("arm_height", 0.16, 0.26)
    arm_w = p.uniform("arm_width", 0.035 * size, 0.07 * size)
    arm_t = p.uniform("arm_thickness", 0.025 * size, 0.05 * size)
    post_t = p.uniform("arm_post_thickness", MIN_THICKNESS * size, arm_w)
    front = -depth / 2 + p.uniform("arm_setback", 0.0, 0.08)
    rear = back_y + (height + arm_t) * math.tan(tilt)
    round_ = p.choice("arm_post_style", ["square", "round"]) == "round"
    top = seat_h + height
    parts = []
    for side in (-1.0, 1.0):
        x = side * (width / 2 - arm_w / 2)
        parts.append(_box([x - arm_w / 2, front, top - arm_t], [x + arm_w / 2, rear, top]))
        post_y = front + post_t / 2 + 0.01
        parts.append(
            _bar([x, post_y, seat_h - seat_t / 2], [x, post_y, top - arm_t / 2], post_t, round_)
        )
    return parts


# table -----------------------------------------------------------------------------------


def table(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """A table: rectangular, square or round top on legs (maybe apron, shelf) or pedestals.

    :param rng: the only source of randomness.
    :returns: ``(mesh, params)``, the mesh Y-up in [-0.45, 0.45]^3.
    """
    p = _Params(rng)
    top_shape = p.choice("top_shape", ["rect", "square", "round"], p=[0.45, 0.2, 0.35])
    height = p.uniform("height", 0.42, 0.78)
    if top_shape == "rect":
        length = p.uniform("length", 0.9, 1.6)
        width = round(length / p.uniform("aspect", 1.3, 2.0), 4)
    else:
        length = width = p.uniform("length" if top_shape == "square" else "diameter", 0.6, 1.2)
    size = max(length, height)
    top_t = p.uniform("top_thickness", 0.025 * size, 0.055 * size)
    under = height - top_t
    parts: list[trimesh.Trimesh] = []
    if top_shape == "round":
        parts.append(_disc(length / 2, under, height))
    else:
        parts.append(_box([-length / 2, -width / 2, under], [length / 2, width / 2, height]))

    legs_p = [0.4, 0.6] if top_shape == "round" else [0.75, 0.25]
    if p.choice("base", ["legs", "pedestal"], p=legs_p) == "legs":
        parts += _table_legs(p, size, top_shape, length, width, under, top_t)
    elif top_shape == "rect":
        parts += _table_trestle(p, size, length, width, under + top_t / 2)
    else:
        parts += _table_pedestal(p, size, min(length, width), under + top_t / 2)
    return _assemble(parts), p.values


def _table_legs(
    p: _Params,
    size: float,
    top_shape: str,
    length: float,
    width: float,
    under: float,
    top_t: float,
) -> list[trimesh.Trimesh]:
    style = p.choice("leg_style", ["square", "round"])
    thick = p.uniform("leg_thickness", 0.025 * size, 0.06 * size)
    round_ = style == "round"
    top_z = under + top_t / 2
    parts = []
    if top_shape == "round":
        count = p.integer("legs", 3, 4)
        ring = length / 2 * p.uniform("leg_ring_fraction", 0.55, 0.85)
        angles = 2 * np.pi * np.arange(count) / count + np.pi / 4
        feet = [(ring * math.cos(a), ring * math.sin(a)) for a in angles]
        parts += [_bar([x, y, 0.0], [x, y, top_z], thick, round_) for x, y in feet]
        if p.flag("apron", 0.5):
            import trimesh

            apron_h = p.uniform("apron_height", 0.04, 0.1)
            apron_t = max(0.6 * thick, MIN_THICKNESS * size)
            transform = np.eye(4)
            transform[2, 3] = under - apron_h / 2 + top_t / 4
            parts.append(
                trimesh.creation.annulus(
                    r_min=ring - apron_t / 2,
                    r_max=ring + apron_t / 2,
                    height=apron_h + top_t / 2,
                    sections=SECTIONS * 2,
                    transform=transform,
                )
            )
        return parts

    inset = p.uniform("leg_inset", 0.0, 0.12 * min(length, width))
    x, y = length / 2 - inset - thick / 2, width / 2 - inset - thick / 2
    corners = [(-x, -y), (x, -y), (x, y), (-x, y)]
    parts += [_bar([cx, cy, 0.0], [cx, cy, top_z], thick, round_) for cx, cy in corners]
    if p.flag("apron", 0.6):
        apron_h = p.uniform("apron_height", 0.05, 0.12)
        apron_t = max(0.5 * thick, MIN_THICKNESS * size)
        z0, z1 = under - apron_h, top_z
        for sx in (-1, 1):
            parts.append(_box([sx * x - apron_t / 2, -y, z0], [sx * x + apron_t / 2, y, z1]))
        for sy in (-1, 1):
            parts.append(_box([-x, sy * y - apron_t / 2, z0], [x, sy * y + apron_t / 2, z1]))
    if p.flag("shelf", 0.25):
        shelf_z = p.uniform("shelf_height_fraction", 0.1, 0.3) * under
        shelf_t = p.uniform("shelf_thickness", MIN_THICKNESS * size, 0.04 * size)
        parts.append(_box([-x, -y, shelf_z], [x, y, shelf_z + shelf_t]))
    return parts


def _table_pedestal(p: _Params, size: float, span: float, top_z: float) -> list[trimesh.Trimesh]:
    """One central column on a revolved foot or on four radial feet."""
    column_r = p.uniform("column_radius", 0.03 * size, 0.07 * size)
    parts = [_disc(column_r, 0.0, top_z)]
    foot_r = p.uniform("foot_radius", 0.25 * span, 0.45 * span)
    foot_h = p.uniform("foot_height", 0.025 * size, 0.07 * size)
    if p.choice("foot", ["disc", "cross"]) == "disc":
        # a low cone: flat underside, sloping up to the column
        parts.append(
            _revolved([[0, 0], [foot_r, 0], [foot_r, foot_h / 3], [column_r, foot_h], [0, foot_h]])
        )
    else:
        for angle in np.pi / 4 + np.pi / 2 * np.arange(4):
            end = [foot_r * math.cos(angle), foot_r * math.sin(angle), foot_h / 2]
            parts.append(_bar([0.0, 0.0, foot_h / 2], end, foot_h, False))
    return parts


def _table_trestle(
    p: _Params, size: float, length: float, width: float, top_z: float
) -> list[trimesh.Trimesh]:
    """Two columns on foot bars across the width, joined by a stretcher."""
    at = p.uniform("trestle_offset_fraction", 0.25, 0.4) * length
    post = p.uniform("trestle_thickness", 0.035 * size, 0.08 * size)
    foot_h = p.uniform("foot_height", 0.025 * size, 0.06 * size)
    foot_len = p.uniform("foot_length_fraction", 0.6, 0.95) * width
    bar_z = p.uniform("stretcher_height_fraction", 0.2, 0.5) * top_z
    parts = []
    for sx in (-1.0, 1.0):
        cx = sx * at
        parts.append(_box([cx - post / 2, -post / 2, 0.0], [cx + post / 2, post / 2, top_z]))
        parts.append(
            _box([cx - post / 2, -foot_len / 2, 0.0], [cx + post / 2, foot_len / 2, foot_h])
        )
    bar = max(0.6 * post, MIN_THICKNESS * size)
    parts.append(_box([-at, -bar / 2, bar_z - bar / 2], [at, bar / 2, bar_z + bar / 2]))
    return parts


# lamp ------------------------------------------------------------------------------------


def lamp(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """A lamp: revolved base, straight or angled stem, a revolved shade (shell), maybe a bulb.

    :param rng: the only source of randomness.
    :returns: ``(mesh, params)``, the mesh Y-up in [-0.45, 0.45]^3.
    """
    p = _Params(rng)
    height = 1.0  # model units: the lamp is built 1 tall, everything else relative to it
    base_r = p.uniform("base_radius", 0.1, 0.22)
    base_h = p.uniform("base_height", 0.03, 0.08)
    base_style = p.choice("base_style", ["disc", "dome", "stepped"])
    parts = [_revolved(_lamp_base_profile(base_style, base_r, base_h))]

    stem_r = p.uniform("stem_radius", MIN_THICKNESS / 2 * height, 0.025 * height)
    shade_h = p.uniform("shade_height", 0.18, 0.35)
    shade_style = p.choice("shade_style", ["cone", "drum", "bell", "dome"])
    bottom_r = p.uniform("shade_bottom_radius", 0.12, 0.25)
    top_r = _shade_top_radius(p, shade_style, bottom_r)
    wall = p.uniform("shade_wall", MIN_THICKNESS * height, 0.03 * height)
    shade_z = height - shade_h  # the shade's rim sits here
    # the holder the bulb sits on; under a dome the rod goes on up into the crown
    holder_z = shade_z + 0.35 * shade_h
    rod_top = height - wall / 2 if shade_style == "dome" else holder_z

    x_top = 0.0
    if p.choice("stem_style", ["straight", "angled"], p=[0.65, 0.35]) == "straight":
        parts.append(_disc(stem_r, base_h / 2, rod_top))
    else:
        # up to a knee, out to an elbow just under the rim, then up into the shade
        knee = p.uniform("knee_height", 0.25, 0.45)
        x_top = p.uniform("arm_reach", 0.1, 0.25)
        elbow = [x_top, 0.0, shade_z - 0.03]
        parts.append(_disc(stem_r, base_h / 2, knee))
        parts.append(_sphere([0.0, 0.0, knee], 1.6 * stem_r, 1))
        parts.append(_bar([0.0, 0.0, knee], elbow, 2 * stem_r, True))
        parts.append(_sphere(elbow, 1.6 * stem_r, 1))
        parts.append(_disc(stem_r, elbow[2], rod_top, x=x_top))

    parts.append(
        _revolved(_shade_profile(shade_style, bottom_r, top_r, shade_h, wall), shade_z, x_top)
    )
    if p.flag("bulb", 0.6):
        room = _shade_radius_at(shade_style, bottom_r, top_r, 0.35) - wall
        bulb_r = round(p.uniform("bulb_fraction", 0.5, 0.8) * room, 4)
        parts.append(_sphere([x_top, 0.0, holder_z], bulb_r))
    if shade_style != "dome":
        # a spider: three spokes from the holder to the shade's upper rim
        spoke = max(stem_r, MIN_THICKNESS / 2 * height)
        rim_r, rim_z = top_r - wall / 2, height - wall / 2
        for angle in 2 * np.pi * np.arange(3) / 3:
            end = [x_top + rim_r * math.cos(angle), rim_r * math.sin(angle), rim_z]
            parts.append(_bar([x_top, 0.0, holder_z], end, 2 * spoke, True))
    return _assemble(parts), p.values


def _lamp_base_profile(style: str, radius: float, height: float) -> list[list[float]]:
    if style == "disc":
        bevel = min(height / 3, radius / 6)
        return [
            [0, 0],
            [radius, 0],
            [radius, height - bevel],
            [radius - bevel, height],
            [0, height],
        ]
    if style == "dome":
        angles = np.linspace(0.0, np.pi / 2, 7)
        arc = [[radius * math.cos(a), height * math.sin(a)] for a in angles[:-1]]
        return [[0, 0], *arc, [0, height]]
    step = height / 2
    return [
        [0, 0],
        [radius, 0],
        [radius, step],
        [0.6 * radius, step],
        [0.6 * radius, height],
        [0, height],
    ]


def _shade_top_radius(p: _Params, style: str, bottom_r: float) -> float:
    if style == "cone":
        return round(bottom_r * p.uniform("shade_taper_fraction", 0.45, 0.75), 4)
    if style == "bell":
        return round(bottom_r * p.uniform("shade_taper_fraction", 0.4, 0.6), 4)
    return bottom_r


def _shade_radius_at(style: str, bottom_r: float, top_r: float, t: float) -> float:
    """Outer radius of the shade at relative height ``t`` in [0, 1]."""
    if style == "bell":
        return top_r + (bottom_r - top_r) * (1 - t) ** 2
    if style == "dome":
        return bottom_r * math.sqrt(max(1 - t * t, 0.0))
    return bottom_r + (top_r - bottom_r) * t


def _shade_profile(
    style: str, bottom_r: float, top_r: float, shade_h: float, wall: float
) -> list[list[float]]:
    """The (r, z) loop of a shade shell: up the outside, back down the inside."""
    if style == "dome":  # a closed crown, open underneath
        angles = np.linspace(0.0, np.pi / 2, 9)
        outer = [[bottom_r * math.cos(a), shade_h * math.sin(a)] for a in angles]
        inner = [[(bottom_r - wall) * math.cos(a), (shade_h - wall) * math.sin(a)] for a in angles]
        return [*outer[:-1], [0.0, shade_h], [0.0, shade_h - wall], *inner[-2::-1]]
    t = np.linspace(0.0, 1.0, 7 if style == "bell" else 2)
    radii = np.array([_shade_radius_at(style, bottom_r, top_r, float(v)) for v in t])
    z = t * shade_h
    outer = np.stack([radii, z], axis=1)
    inner = np.stack([radii - wall, z], axis=1)[::-1]
    return [*outer.tolist(), *inner.tolist()]


# mug -------------------------------------------------------------------------------------


def mug(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """A mug: a revolved cup with real walls (open top, closed bottom) and a tube handle.

    :param rng: the only source of randomness.
    :returns: ``(mesh, params)``, the mesh Y-up in [-0.45, 0.45]^3.
    """
    p = _Params(rng)
    height = 1.0  # model units
    radius = p.uniform("radius", 0.3, 0.45)
    wall = p.uniform("wall", 0.035, 0.07)
    floor = p.uniform("floor", 0.05, 0.1)
    style = p.choice("body", ["straight", "tapered", "barrel"])
    # Both handle ends must land inside the wall, so between them the outer radius may
    # change by less than the wall thickness: a gentle taper, a bulge symmetric about them.
    slope = p.uniform("taper", -0.4 * wall, 0.4 * wall) if style == "tapered" else 0.0
    bulge = p.uniform("bulge", 0.01, 0.05) if style == "barrel" else 0.0

    def outer(z: np.ndarray) -> np.ndarray:
        return radius + slope * z / height + bulge * np.sin(np.pi * z / height)

    z = np.linspace(0.0, height, 9)
    inner_z = z[z > floor]
    if p.flag("foot", 0.4):  # the underside is recessed inside a foot ring
        recess = p.uniform("foot_recess", 0.02, 0.5 * floor)
        ring_in = radius - p.uniform("foot_width", 0.04, 0.1)
        underside = [[0.0, recess], [ring_in, recess], [ring_in, 0.0]]
    else:
        underside = [[0.0, 0.0]]
    profile = [
        *underside,
        *np.stack([outer(z), z], 1).tolist(),
        *np.stack([outer(inner_z[::-1]) - wall, inner_z[::-1]], 1).tolist(),
        [float(outer(np.float64(floor))) - wall, floor],
        [0.0, floor],
    ]
    parts = [_revolved(profile)]

    tube = p.uniform("handle_tube_radius", 0.025, 0.045)
    reach = p.uniform("handle_radius", 0.2, 0.3)
    center_z = p.uniform("handle_height", 0.45, 0.55) * height
    z_ends = np.array([center_z - reach, center_z + reach])
    r_ends = outer(z_ends)
    # both ends inside the wall: between max(inner) and min(outer)
    x = float((r_ends.min() + r_ends.max() - wall) / 2)
    flat = p.choice("handle_profile", ["round", "flat"]) == "flat"
    width = round(tube * p.uniform("handle_flatness", 1.4, 2.0), 4) if flat else tube
    handle = _arc_tube([x, 0.0, center_z], reach, tube, -np.pi / 2, np.pi / 2, width)
    stretch = p.uniform("handle_stretch", 0.7, 1.3)
    handle.vertices[:, 0] = x + (handle.vertices[:, 0] - x) * stretch
    parts.append(handle)
    return _assemble(parts), p.values


@hookimpl
def md_register_shapes(register) -> None:
    register("chair", chair, description="chairs: 4 legs or pedestal, solid/slat/rail back, arms")
    register("table", table, description="tables: rect/square/round top, legs or pedestal")
    register("lamp", lamp, description="lamps: revolved base and shade, straight or angled stem")
    register("mug", mug, description="mugs: hollow revolved cup with a tube handle")
