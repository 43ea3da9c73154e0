"""The ``mug`` shape family (see :mod:`md_plugins.shapes.parts` for the conventions)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from md_plugins.shapes.parts import Params, arc_tube, assemble, revolved
from mdcore.hookspecs import hookimpl

if TYPE_CHECKING:
    import trimesh


def mug(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict[str, Any]]:
    """A mug: a revolved cup with real walls (open top, closed bottom) and a tube handle.

    :param rng: the only source of randomness.
    :returns: ``(mesh, params)``, the mesh Y-up in [-0.45, 0.45]^3.
    """
    p = Params(rng)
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
    parts = [revolved(profile)]

    tube = p.uniform("handle_tube_radius", 0.025, 0.045)
    reach = p.uniform("handle_radius", 0.2, 0.3)
    center_z = p.uniform("handle_height", 0.45, 0.55) * height
    z_ends = np.array([center_z - reach, center_z + reach])
    r_ends = outer(z_ends)
    # both ends inside the wall: between max(inner) and min(outer)
    x = float((r_ends.min() + r_ends.max() - wall) / 2)
    flat = p.choice("handle_profile", ["round", "flat"]) == "flat"
    width = round(tube * p.uniform("handle_flatness", 1.4, 2.0), 4) if flat else tube
    handle = arc_tube([x, 0.0, center_z], reach, tube, -np.pi / 2, np.pi / 2, width)
    stretch = p.uniform("handle_stretch", 0.7, 1.3)
    handle.vertices[:, 0] = x + (handle.vertices[:, 0] - x) * stretch
    parts.append(handle)
    return assemble(parts), p.values


@hookimpl
def md_register_shapes(register) -> None:
    register("mug", mug, description="mugs: hollow revolved cup with a tube handle")
