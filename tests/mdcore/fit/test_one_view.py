"""One depth image as a fitting target: camera.json, depth files, the view's geometry, the fit."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import trimesh

from mdcore import get
from mdcore.errors import MdError
from mdcore.fit.config import fit_config
from mdcore.fit.fitter import make_fitter
from mdcore.fit.one_view import (
    ViewCamera,
    behind_surface,
    fit_view,
    load_depth,
    render_view,
)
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


def test_camera_json_round_trips_and_fills_the_optional_fields():
    camera = ViewCamera.orbit(3, size=40)
    again = ViewCamera.from_json(camera.to_json(), "camera.json")
    assert again == camera
    assert torch.equal(again.cameras().view, camera.cameras().view)
    # the camera looks at the origin from the ring: the origin projects to the image centre
    centre = camera.cameras().project(torch.zeros(1, 3), camera.size)[0, 0]
    torch.testing.assert_close(centre[:2], torch.tensor([20.0, 20.0]))
    assert math.isclose(float(centre[2]), 2.5, rel_tol=1e-6)

    text = json.dumps({"eye": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0]} | {"fov_deg": 40})
    minimal = ViewCamera.from_json(text[:-1] + ', "size": [30, 20]}', "c.json")
    assert minimal.size == (30, 20) and minimal.near == 0.1 and minimal.depth_unit == 0.001


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"eye": [0, 0, 3], "target": [0, 0, 0], "size": [8, 8]}, "missing up, fov_deg"),
        ({**ViewCamera.orbit(0).__dict__, "fov": 3}, "unknown fov"),
        ({**ViewCamera.orbit(0).__dict__, "size": [8]}, r"size must be \[height, width\]"),
        ({**ViewCamera.orbit(0).__dict__, "eye": [1, 2]}, r"expected \[x, y, z\]"),
        ({**ViewCamera.orbit(0).__dict__, "fov_deg": 180}, r"fov_deg must be in \(0, 180\)"),
    ],
)
def test_a_bad_camera_file_is_one_line_naming_the_field(tmp_path, values, message):
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(values))
    with pytest.raises(MdError, match=message) as caught:
        ViewCamera.load(path)
    assert "\n" not in str(caught.value) and str(path) in str(caught.value)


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


def test_the_one_view_fit_reproduces_its_view():
    grid = get("grid", "bcc")(resolution=16)
    view = render_view(box(), ViewCamera.orbit(1, size=64), RENDERER)
    config = fit_config("fast", iters_sdf=20, iters_offsets=30)
    result = fit_view(view, grid, config, torch.device("cpu"))
    assert math.isnan(result.chamfer) and set(result.losses) == {"depth", "mask"}
    assert set(result.sdf.unique().tolist()) == {-1.0, 1.0}
    (mesh,) = make_fitter(grid, config, "cpu").extract(result.sdf[None], result.deform[None])
    again = render_view(mesh, view.camera, RENDERER)
    both = again.mask & view.mask
    assert float(both.sum() / (again.mask | view.mask).sum()) > 0.95  # silhouette IoU
    assert float((again.depth - view.depth).abs()[both].mean()) < 0.3 * grid.spacing
