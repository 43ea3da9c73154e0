"""The ``table`` shape family (see :mod:`md_plugins.shapes.parts` for the conventions)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from md_plugins.shapes.parts import (
    MIN_THICKNESS,
    SECTIONS,
    Params,
    assemble,
    bar,
    box,
    disc,
    revolved,
)
from mdcore.hookspecs import hookimpl

if TYPE_CHECKING:
    import trimesh


def table(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """A table: rectangular, square or round top on legs (maybe apron, shelf) or pedestals.

    :param rng: the only source of randomness.
    :returns: ``(mesh, params)``, the mesh Y-up in [-0.45, 0.45]^3.
    """
    p = Params(rng)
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
        parts.append(disc(length / 2, under, height))
    else:
        parts.append(box([-length / 2, -width / 2, under], [length / 2, width / 2, height]))

    legs_p = [0.4, 0.6] if top_shape == "round" else [0.75, 0.25]
    if p.choice("base", ["legs", "pedestal"], p=legs_p) == "legs":
        parts += _table_legs(p, size, top_shape, length, width, under, top_t)
    elif top_shape == "rect":
        parts += _table_trestle(p, size, length, width, under + top_t / 2)
    else:
        parts += _table_pedestal(p, size, min(length, width), under + top_t / 2)
    return assemble(parts), p.values


def _table_legs(
    p: Params,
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
        parts += [bar([x, y, 0.0], [x, y, top_z], thick, round_) for x, y in feet]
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
    parts += [bar([cx, cy, 0.0], [cx, cy, top_z], thick, round_) for cx, cy in corners]
    if p.flag("apron", 0.6):
        apron_h = p.uniform("apron_height", 0.05, 0.12)
        apron_t = max(0.5 * thick, MIN_THICKNESS * size)
        z0, z1 = under - apron_h, top_z
        for sx in (-1, 1):
            parts.append(box([sx * x - apron_t / 2, -y, z0], [sx * x + apron_t / 2, y, z1]))
        for sy in (-1, 1):
            parts.append(box([-x, sy * y - apron_t / 2, z0], [x, sy * y + apron_t / 2, z1]))
    if p.flag("shelf", 0.25):
        shelf_z = p.uniform("shelf_height_fraction", 0.1, 0.3) * under
        shelf_t = p.uniform("shelf_thickness", MIN_THICKNESS * size, 0.04 * size)
        parts.append(box([-x, -y, shelf_z], [x, y, shelf_z + shelf_t]))
    return parts


def _table_pedestal(p: Params, size: float, span: float, top_z: float) -> list[trimesh.Trimesh]:
    """One central column on a revolved foot or on four radial feet."""
    column_r = p.uniform("column_radius", 0.03 * size, 0.07 * size)
    parts = [disc(column_r, 0.0, top_z)]
    foot_r = p.uniform("foot_radius", 0.25 * span, 0.45 * span)
    foot_h = p.uniform("foot_height", 0.025 * size, 0.07 * size)
    if p.choice("foot", ["disc", "cross"]) == "disc":
        # a low cone: flat underside, sloping up to the column
        parts.append(
            revolved([[0, 0], [foot_r, 0], [foot_r, foot_h / 3], [column_r, foot_h], [0, foot_h]])
        )
    else:
        for angle in np.pi / 4 + np.pi / 2 * np.arange(4):
            end = [foot_r * math.cos(angle), foot_r * math.sin(angle), foot_h / 2]
            parts.append(bar([0.0, 0.0, foot_h / 2], end, foot_h, False))
    return parts


def _table_trestle(
    p: Params, size: float, length: float, width: float, top_z: float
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
        parts.append(box([cx - post / 2, -post / 2, 0.0], [cx + post / 2, post / 2, top_z]))
        parts.append(
            box([cx - post / 2, -foot_len / 2, 0.0], [cx + post / 2, foot_len / 2, foot_h])
        )
    bar = max(0.6 * post, MIN_THICKNESS * size)
    parts.append(box([-at, -bar / 2, bar_z - bar / 2], [at, bar / 2, bar_z + bar / 2]))
    return parts


@hookimpl
def md_register_shapes(register) -> None:
    register("table", table, description="tables: rect/square/round top, legs or pedestal")
