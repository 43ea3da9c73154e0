"""Perspective-correct interpolation against exact ray casts, for every registered renderer.

The reference is written from scratch in numpy float64: a pinhole ray through each pixel
centre (built from eye, target and up, not from :class:`mdcore.render.cameras.Cameras`), hit
against the plane or the triangles in world space. Nothing here shares code with the
rasterizers or with :func:`mdcore.render.interpolate.interpolate`, and the planes are tilted
against the view, where screen-space and perspective-correct interpolation differ.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import mdcore
from mdcore.geometry.mesh import Mesh
from mdcore.render.cameras import look_at
from mdcore.render.types import BACKGROUND_DEPTH

RENDERERS = ["torch", "warp"]
HEIGHT, WIDTH = 48, 64
FOV = 60.0  # wide: a strong perspective


def pinhole_rays(eye, target, up, fov_deg: float, height: int, width: int):
    """``(origin [3], directions [H, W, 3])`` through pixel centres; each direction has unit
    component along the viewing axis, so a hit's ray parameter is its view depth."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    tan = math.tan(math.radians(fov_deg) / 2)
    rows, cols = np.mgrid[0:height, 0:width] + 0.5
    x = (cols - width / 2) / (height / 2) * tan  # x right
    y = (height / 2 - rows) / (height / 2) * tan  # y up, rows down
    directions = forward + x[..., None] * right + y[..., None] * true_up
    return eye, directions


def tilted_quad(tilt_deg: float, half: float = 0.5):
    """A square of side ``2 * half`` through the origin, its normal tilted from +z about x and
    y; two triangles wound counter-clockwise seen from the normal's side."""
    a, b = math.radians(tilt_deg), math.radians(0.6 * tilt_deg)
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rotation = ry @ rx
    square = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0.0]])
    verts = square @ rotation.T + np.array([0.05, -0.03, 0.0])
    return verts, np.array([[0, 1, 2], [0, 2, 3]]), rotation[:, 2], rotation


EYE, TARGET, UP = (0.35, 0.25, 1.2), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)


def render(name: str, verts: np.ndarray, faces: np.ndarray, layers: int = 1):
    renderer = mdcore.get("renderer", name)(device="cpu")
    mesh = Mesh(torch.from_numpy(verts), torch.from_numpy(faces))
    cams = look_at(torch.tensor([EYE], dtype=torch.float64), TARGET, UP, fov_deg=FOV)
    return renderer.render(mesh, cams, (HEIGHT, WIDTH), layers=layers)


@pytest.mark.parametrize("name", RENDERERS)
@pytest.mark.parametrize("tilt", [35.0, 62.0])
def test_depth_and_bary_point_are_the_exact_ray_plane_hit(name, tilt):
    verts, faces, normal, rotation = tilted_quad(tilt)
    out = render(name, verts, faces)
    origin, rays = pinhole_rays(EYE, TARGET, UP, FOV, HEIGHT, WIDTH)
    t = ((verts[0] - origin) @ normal) / (rays @ normal)  # [H, W] depth of the plane hit
    hit = origin + t[..., None] * rays
    local = (hit - verts.mean(0)) @ rotation[:, :2]  # in the quad's own frame: side 1
    margin = 0.01  # a band around the border, where a pixel centre may fall either way
    inside = (np.abs(local) < 0.5 - margin).all(-1)
    outside = (np.abs(local) > 0.5 + margin).any(-1)

    ids = out.tri_id[0, 0, 0].numpy()
    assert inside.sum() > 0.08 * HEIGHT * WIDTH and outside.sum() > 100
    assert (ids[inside] >= 0).all() and (ids[outside] < 0).all()
    covered = ids >= 0
    depth = out.depth[0, 0, 0].numpy()
    np.testing.assert_allclose(depth[covered], t[covered], rtol=1e-6)
    assert (depth[~covered] == BACKGROUND_DEPTH).all()
    # the barycentric combination of the face's corners is the ray's hit point
    bary = out.bary[0, 0, 0].numpy()[covered]
    point = np.einsum("pi,pij->pj", bary, verts[faces[ids[covered]]])
    np.testing.assert_allclose(point, hit[covered], atol=1e-6)
    assert (bary > -1e-9).all() and np.allclose(bary.sum(-1), 1.0)
    facing = normal if (origin - verts[0]) @ normal > 0 else -normal
    np.testing.assert_allclose(
        out.normal[0, 0, 0].numpy()[covered], np.broadcast_to(facing, (covered.sum(), 3)), atol=1e-9
    )
    # the plane really is seen at a slant: depth spans a good range across the image
    assert t[covered].max() - t[covered].min() > 0.3


def ray_cast(verts: np.ndarray, faces: np.ndarray, origin: np.ndarray, rays: np.ndarray):
    """Nearest and second-nearest triangle hit per ray (Moller-Trumbore, one triangle at a
    time), the second at least 2**-13 relative depth behind the first, as depth peeling.

    :returns: ``ids [2, H, W]`` (-1: none), ``depth [2, H, W]``, ``bary [2, H, W, 3]``.
    """
    shape = rays.shape[:-1]
    t_all = np.full((len(faces), *shape), np.inf)
    uv_all = np.zeros((len(faces), *shape, 2))
    for f, (a, b, c) in enumerate(verts[faces]):
        e1, e2 = b - a, c - a
        p = np.cross(rays, e2)
        det = p @ e1
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = origin - a
            u = (p @ s) * inv
            q = np.cross(s, e1)
            v = (rays @ q) * inv
            t = (q @ e2) * inv
        ok = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        t_all[f] = np.where(ok, t, np.inf)
        uv_all[f] = np.stack([u, v], -1)
    ids = np.full((2, *shape), -1)
    depth = np.full((2, *shape), np.inf)
    bary = np.zeros((2, *shape, 3))
    first = t_all.min(0)
    behind = np.where(t_all > first * (1 + 2.0**-13), t_all, np.inf)
    for layer, values in enumerate((t_all, behind)):
        best = values.argmin(0)
        found = np.isfinite(values.min(0))
        ids[layer] = np.where(found, best, -1)
        depth[layer] = values.min(0)
        uv = np.take_along_axis(uv_all, best[None, ..., None], 0)[0]
        bary[layer] = np.stack([1 - uv[..., 0] - uv[..., 1], uv[..., 0], uv[..., 1]], -1)
    return ids, depth, bary


def soup(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Thirty big random triangles through the unit cube: tilted, intersecting, overlapping."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.5, 0.5, (90, 3)), np.arange(90).reshape(30, 3)


@pytest.mark.parametrize("name", RENDERERS)
def test_two_layers_of_a_triangle_soup_match_a_ray_cast(name):
    verts, faces = soup(7)
    out = render(name, verts, faces, layers=2)
    origin, rays = pinhole_rays(EYE, TARGET, UP, FOV, HEIGHT, WIDTH)
    ids, depth, bary = ray_cast(verts, faces, origin, rays)
    got = out.tri_id[0, 0].numpy()
    assert (ids[0] >= 0).mean() > 0.25 and (ids[1] >= 0).mean() > 0.15
    same = got == ids
    assert same.mean() > 0.99  # a pixel centre on an edge or a near tie may go either way
    hit = same & (ids >= 0)
    np.testing.assert_allclose(out.depth[0, 0].numpy()[hit], depth[hit], rtol=1e-6)
    np.testing.assert_allclose(out.bary[0, 0].numpy()[hit], bary[hit], atol=1e-6)
    corners = verts[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    np.testing.assert_allclose(out.normal[0, 0].numpy()[hit], normals[ids[hit]], atol=1e-9)
    assert (out.depth[0, 0].numpy()[got < 0] == BACKGROUND_DEPTH).all()
