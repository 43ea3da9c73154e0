"""One depth image and its camera (mdcore.fit.depth_view): depth files and the view's
geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from mdcore import get
from mdcore.errors import MdError
from mdcore.fit.depth_view import behind_surface, load_depth, render_view
from mdcore.fit.view_camera import ViewCamera
from mdcore.geometry.mesh import Mesh
from mdcore.render.types import BACKGROUND_DEPTH

RENDERER = get("renderer", "torch")(device="cpu")


def box() -> Mesh:
    """x in [-0.3, 0.3], y in [-0.2, 0.2], z in [-0.25, 0.25]."""
    return Mesh.from_trimesh(trimesh.creation.box([0.6, 0.4, 0.5]))


def front_camera(**changes) -> ViewCamera:
    """On the +z axis, 2.5 from the origin, looking at it: the box's z = 0.25 face faces it."""
    values = {"eye": (0.0, 0.0, 2.5), "target": (0.0, 0.0, 0.0), "up": (0.0, 1.0, 0.0)}
    return ViewCamera(**{**values, "fov_deg": 30.0, "size": (48, 64), **changes})


def test_depth_files_load_as_the_view_they_hold(tmp_path):
    from PIL import Image

    view = render_view(box(), front_camera(), RENDERER)
    # the box's front face at depth 2.5 - 0.25 fills the middle of the image
    assert math.isclose(float(view.depth[24, 32]), 2.25, abs_tol=1e-5)
    assert not view.mask[0, 0] and view.depth[0, 0] == BACKGROUND_DEPTH

    np.save(tmp_path / "depth.npy", view.saved_depth())
    again = load_depth(tmp_path / "depth.npy", view.camera)
    assert torch.equal(again.mask, view.mask) and torch.equal(again.depth, view.depth)

    steps = np.round(view.saved_depth() / view.camera.depth_unit).astype(np.uint16)
    Image.fromarray(steps).save(tmp_path / "depth.png")
    png = load_depth(tmp_path / "depth.png", view.camera)
    assert torch.equal(png.mask, view.mask)
    assert float((png.depth - view.depth).abs().max()) <= view.camera.depth_unit / 2 + 1e-6


def test_a_depth_image_of_another_size_or_kind_is_one_clear_error(tmp_path):
    np.save(tmp_path / "small.npy", np.ones((48, 60), np.float32))
    with pytest.raises(MdError, match=r"is \[48, 60\].*says size \[48, 64\]"):
        load_depth(tmp_path / "small.npy", front_camera())
    np.save(tmp_path / "empty.npy", np.zeros((48, 64), np.float32))
    with pytest.raises(MdError, match="sees nothing"):
        load_depth(tmp_path / "empty.npy", front_camera())
    (tmp_path / "depth.exr").write_bytes(b"x")
    with pytest.raises(MdError, match=r"\.npy .* or \.png"):
        load_depth(tmp_path / "depth.exr", front_camera())


def test_behind_surface_measures_along_the_view_axis():
    view = render_view(box(), front_camera(), RENDERER)
    points = torch.tensor(
        [
            [0.0, 0.0, 0.6],  # in front of the front face, on the axis
            [0.1, 0.05, -0.4],  # behind the box
            [0.0, 0.0, 0.25],  # on the front face
            [0.0, 0.45, 0.0],  # above the box, inside the image: its ray meets nothing
            [3.0, 0.0, 0.0],  # outside the image
            [0.0, 0.0, 2.45],  # nearer than near
        ]
    )
    behind = behind_surface(view, points)
    torch.testing.assert_close(behind[:3], torch.tensor([-0.35, 0.65, 0.0]), atol=1e-5, rtol=0)
    assert behind[3] == -math.inf and behind[4] == math.inf and behind[5] == math.inf
