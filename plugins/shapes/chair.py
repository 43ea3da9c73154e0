"""The ``chair`` shape family (see :mod:`md_plugins.shapes.parts` for the conventions)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from md_plugins.shapes.parts import MIN_THICKNESS, Params, assemble, bar, box, disc, tilt_about_x
from mdcore.hookspecs import hookimpl

if TYPE_CHECKING:
    import trimesh


def chair(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """A chair: seat, 4 legs or a pedestal with star feet, a solid/slat/rail back, maybe arms.

    :param rng: the only source of randomness.
    :returns: ``(mesh, params)``, the mesh Y-up in [-0.45, 0.45]^3.
    """
    p = Params(rng)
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
        parts.append(disc(width / 2, seat_bottom, seat_h))
    else:
        parts.append(box([-width / 2, -depth / 2, seat_bottom], [width / 2, depth / 2, seat_h]))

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
    tilt_about_x(back, tilt, [0.0, back_y, seat_h])
    parts += back

    if seat_shape == "rect" and p.flag("arms", 0.45):
        parts += _chair_arms(p, size, width, depth, seat_h, seat_t, back_y, tilt)
    return assemble(parts), p.values


def _chair_legs(
    p: Params, size: float, width: float, depth: float, seat_shape: str, top_z: float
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
    parts = [bar(b, t, thick, style == "round") for b, t in zip(bottoms, tops, strict=True)]

    pattern = p.choice("stretchers", ["none", "h", "box"], p=[0.5, 0.25, 0.25])
    if pattern != "none":
        height = p.uniform("stretcher_height", 0.08, 0.25)
        s_thick = p.uniform("stretcher_thickness", MIN_THICKNESS * size, thick)
        at = [b + (t - b) * (height / top_z) for b, t in zip(bottoms, tops, strict=True)]
        round_ = style == "round"
        sides = [(0, 3), (1, 2)] if pattern == "h" else [(0, 1), (1, 2), (2, 3), (3, 0)]
        parts += [bar(at[i], at[j], s_thick, round_) for i, j in sides]
        if pattern == "h":
            parts.append(bar((at[0] + at[3]) / 2, (at[1] + at[2]) / 2, s_thick, round_))
    return parts


def _pedestal_star(p: Params, size: float, top_z: float) -> list[trimesh.Trimesh]:
    """A gas-lift column on a hub with 4 or 5 radial feet, maybe on casters."""
    column_r = p.uniform("column_radius", 0.02 * size, 0.04 * size)
    feet = p.integer("feet", 4, 5)
    reach = p.uniform("foot_length", 0.22, 0.32)
    foot_t = p.uniform("foot_thickness", 0.025 * size, 0.045 * size)
    lift = p.uniform("caster_height", 0.03, 0.05) if p.flag("casters", 0.5) else 0.0
    foot_z = lift + foot_t / 2
    parts = [
        disc(column_r, foot_z, top_z),
        disc(max(1.5 * column_r, foot_t), lift, lift + 1.5 * foot_t),
    ]
    for angle in 2 * np.pi * np.arange(feet) / feet + np.pi / 2:
        end = [reach * math.cos(angle), reach * math.sin(angle), foot_z]
        parts.append(bar([0.0, 0.0, foot_z], end, foot_t, False))
        if lift:
            parts.append(disc(0.6 * foot_t, 0.0, foot_z, end[0], end[1]))
    return parts


def _chair_back(
    p: Params,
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
        return [box([-back_w / 2, y0, z0], [back_w / 2, y1, z1])]
    post = p.uniform("post_width", max(back_t, MIN_THICKNESS * size), 0.06 * size)
    rail = p.uniform("top_rail_height", 0.04 * size, 0.12 * size)
    x_in = back_w / 2 - post
    parts = [
        box([-back_w / 2, y0, z0], [-x_in, y1, z1]),
        box([x_in, y0, z0], [back_w / 2, y1, z1]),
        box([-x_in - post / 2, y0, z1 - rail], [x_in + post / 2, y1, z1]),
    ]
    inner_t = max(0.6 * back_t, MIN_THICKNESS * size)
    ym0, ym1 = back_y - inner_t / 2, back_y + inner_t / 2
    if style == "slats":
        count = p.integer("slats", 2, 5)
        slat_w = p.uniform("slat_width", MIN_THICKNESS * size, 1.2 * x_in / count)
        for cx in np.linspace(-x_in, x_in, count + 2)[1:-1]:
            parts.append(box([cx - slat_w / 2, ym0, z0], [cx + slat_w / 2, ym1, z1 - rail / 2]))
    else:
        count = p.integer("rails", 1, 3)
        rail_h = p.uniform("rail_height", MIN_THICKNESS * size, 0.06 * size)
        for cz in np.linspace(seat_h, z1 - rail, count + 2)[1:-1]:
            parts.append(
                box(
                    [-x_in - post / 2, ym0, cz - rail_h / 2],
                    [x_in + post / 2, ym1, cz + rail_h / 2],
                )
            )
    return parts


def _chair_arms(
    p: Params,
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
        parts.append(box([x - arm_w / 2, front, top - arm_t], [x + arm_w / 2, rear, top]))
        post_y = front + post_t / 2 + 0.01
        parts.append(
            bar([x, post_y, seat_h - seat_t / 2], [x, post_y, top - arm_t / 2], post_t, round_)
        )
    return parts


@hookimpl
def md_register_shapes(register) -> None:
    register("chair", chair, description="chairs: 4 legs or pedestal, solid/slat/rail back, arms")
