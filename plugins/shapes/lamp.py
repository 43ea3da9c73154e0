"""The ``lamp`` shape family (see :mod:`md_plugins.shapes.parts` for the conventions)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from md_plugins.shapes.parts import MIN_THICKNESS, Params, assemble, bar, disc, revolved, sphere
from mdcore.hookspecs import hookimpl

if TYPE_CHECKING:
    import trimesh


def lamp(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """A lamp: revolved base, straight or angled stem, a revolved shade (shell), maybe a bulb.

    :param rng: the only source of randomness.
    :returns: ``(mesh, params)``, the mesh Y-up in [-0.45, 0.45]^3.
    """
    p = Params(rng)
    height = 1.0  # model units: the lamp is built 1 tall, everything else relative to it
    base_r = p.uniform("base_radius", 0.1, 0.22)
    base_h = p.uniform("base_height", 0.03, 0.08)
    base_style = p.choice("base_style", ["disc", "dome", "stepped"])
    parts = [revolved(_lamp_base_profile(base_style, base_r, base_h))]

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
        parts.append(disc(stem_r, base_h / 2, rod_top))
    else:
        # up to a knee, out to an elbow just under the rim, then up into the shade
        knee = p.uniform("knee_height", 0.25, 0.45)
        x_top = p.uniform("arm_reach", 0.1, 0.25)
        elbow = [x_top, 0.0, shade_z - 0.03]
        parts.append(disc(stem_r, base_h / 2, knee))
        parts.append(sphere([0.0, 0.0, knee], 1.6 * stem_r, 1))
        parts.append(bar([0.0, 0.0, knee], elbow, 2 * stem_r, True))
        parts.append(sphere(elbow, 1.6 * stem_r, 1))
        parts.append(disc(stem_r, elbow[2], rod_top, x=x_top))

    parts.append(
        revolved(_shade_profile(shade_style, bottom_r, top_r, shade_h, wall), shade_z, x_top)
    )
    if p.flag("bulb", 0.6):
        room = _shade_radius_at(shade_style, bottom_r, top_r, 0.35) - wall
        bulb_r = round(p.uniform("bulb_fraction", 0.5, 0.8) * room, 4)
        parts.append(sphere([x_top, 0.0, holder_z], bulb_r))
    if shade_style != "dome":
        # a spider: three spokes from the holder to the shade's upper rim
        spoke = max(stem_r, MIN_THICKNESS / 2 * height)
        rim_r, rim_z = top_r - wall / 2, height - wall / 2
        for angle in 2 * np.pi * np.arange(3) / 3:
            end = [x_top + rim_r * math.cos(angle), rim_r * math.sin(angle), rim_z]
            parts.append(bar([x_top, 0.0, holder_z], end, 2 * spoke, True))
    return assemble(parts), p.values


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


def _shade_top_radius(p: Params, style: str, bottom_r: float) -> float:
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


@hookimpl
def md_register_shapes(register) -> None:
    register("lamp", lamp, description="lamps: revolved base and shade, straight or angled stem")
