"""Cameras: look-at frames, projection conventions, sphere layouts."""

from __future__ import annotations

import math

import pytest
import torch

from mdcore.errors import MdError
from mdcore.render.cameras import (
    Cameras,
    fixed_cameras,
    image_size,
    look_at,
    orbit_cameras,
    random_cameras,
)


def test_look_at_conventions():
    cam = look_at(torch.tensor([0.0, 0.0, 3.0]), fov_deg=60.0)
    points = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, -1.0]])
    pix = cam.project(points, (40, 80))
    # origin at the image centre, depth = distance along the view axis
    assert torch.allclose(pix[0], torch.tensor([40.0, 20.0, 3.0]))
    assert pix[1, 0] > 40.0 and torch.isclose(pix[1, 1], torch.tensor(20.0))  # +x is right
    assert pix[2, 1] < 20.0  # +y is up, rows go down
    assert torch.isclose(pix[3, 2], torch.tensor(4.0))
    f = 20.0 / math.tan(math.radians(30.0))
    assert torch.isclose(pix[1, 0], torch.tensor(40.0 + f * 0.5 / 3.0))
    assert torch.allclose(cam.eye, torch.tensor([0.0, 0.0, 3.0]))
    assert torch.allclose(cam.forward, torch.tensor([0.0, 0.0, -1.0]))


def test_projection_matches_intrinsics():
    cams = random_cameras(5, generator=torch.Generator().manual_seed(1))
    points = torch.rand(7, 3) - 0.5
    pix = cams.project(points, (30, 50))  # [5, 7, 3]
    cam = cams.to_camera(points)
    # K acts on (x, -y, -z): the +z-forward, y-down frame the pinhole formulas use
    flipped = cam * torch.tensor([1.0, -1.0, -1.0])
    homogeneous = flipped @ cams.intrinsics((30, 50)).transpose(-1, -2)
    assert torch.allclose(homogeneous[..., :2] / homogeneous[..., 2:], pix[..., :2], atol=1e-4)
    assert torch.allclose(pix[..., 2], -cam[..., 2])


def test_pixels_index_the_image_and_flag_what_is_out_of_view():
    cam = look_at(torch.tensor([0.0, 0.0, 3.0]), fov_deg=60.0)
    points = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 5.0], [40.0, 0.0, 0.0]])
    pixel, depth, in_view = cam.pixels(points, (40, 80))
    x = 40.0 + 20.0 / math.tan(math.radians(30.0)) * 0.5 / 3.0
    assert pixel[:2].tolist() == [20 * 80 + 40, 20 * 80 + int(x)]
    assert torch.allclose(depth[:2], torch.tensor([3.0, 3.0]))
    # behind the camera, and far off to the side: not in view, their index still in the image
    assert in_view.tolist() == [True, True, False, False]
    assert ((pixel >= 0) & (pixel < 40 * 80)).all()


def test_rotations_orthonormal_even_looking_along_up():
    eyes = torch.tensor([[0.0, 2.0, 0.0], [0.0, -2.0, 0.0], [1.0, 1.0, 1.0]])
    cams = look_at(eyes)
    r = cams.rotation
    assert torch.allclose(r @ r.transpose(-1, -2), torch.eye(3).expand(3, 3, 3), atol=1e-6)
    assert torch.allclose(torch.linalg.det(r), torch.ones(3), atol=1e-6)
    assert torch.allclose(cams.eye, eyes, atol=1e-6)
    assert torch.allclose(cams.forward, -torch.nn.functional.normalize(eyes, dim=-1), atol=1e-6)


def test_random_cameras_uniform_and_reproducible():
    a = random_cameras(4000, radius=2.0, generator=torch.Generator().manual_seed(0))
    b = random_cameras(4000, radius=2.0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a.view, b.view)
    assert torch.allclose(a.eye.norm(dim=-1), torch.full((4000,), 2.0), atol=1e-5)
    directions = a.eye / 2.0
    assert directions.mean(0).norm() < 0.05
    # uniform on the sphere: each coordinate is uniform on [-1, 1], variance 1/3
    assert torch.allclose(directions.var(0), torch.full((3,), 1 / 3), atol=0.03)


def test_fixed_cameras_spread_evenly():
    cams = fixed_cameras(24)
    assert torch.equal(cams.view, fixed_cameras(24).view)
    d = torch.nn.functional.normalize(cams.eye, dim=-1)
    assert torch.allclose(cams.eye.norm(dim=-1), torch.full((24,), 2.5), atol=1e-5)
    assert d.mean(0).norm() < 0.05
    cosines = (d @ d.T).fill_diagonal_(-1.0)
    nearest = torch.rad2deg(torch.acos(cosines.max(dim=1).values))
    assert nearest.min() > 25.0 and nearest.max() < 55.0


def test_orbit_cameras_ring():
    cams = orbit_cameras(6, elevation_deg=30.0, radius=3.0)
    elevation = torch.rad2deg(torch.asin(cams.eye[:, 1] / 3.0))
    assert torch.allclose(elevation, torch.full((6,), 30.0), atol=1e-4)


def test_batch_shapes():
    cams = random_cameras(6).reshape(2, 3)
    assert cams.shape == (2, 3) and cams.view.shape == (2, 3, 4, 4)
    pick = cams[torch.tensor([[0], [1]]), torch.tensor([[2, 0], [1, 1]])]
    assert pick.shape == (2, 2)
    assert torch.equal(pick.view[1, 0], cams.view[1, 1])
    assert isinstance(cams[0], Cameras) and len(cams[0]) == 3


def test_image_size():
    assert image_size(32) == (32, 32) and image_size((8, 16)) == (8, 16)
    with pytest.raises(MdError):
        image_size(0)
