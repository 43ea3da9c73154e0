"""Batched look-at perspective cameras around the origin.

Convention (OpenGL-like): a camera looks down its own -z axis with +x to the right and +y up.
``view`` maps world to camera coordinates; *depth* is the positive distance along the view axis,
``-z_camera``. Pixel coordinates put (0, 0) at the top-left image corner with x to the right and
y down, so the centre of pixel (row i, column j) is (j + 0.5, i + 0.5). ``fov`` is the vertical
field of view; pixels are square.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mdcore.errors import MdError

DEFAULT_RADIUS = 2.5
DEFAULT_FOV_DEG = 45.0
DEFAULT_NEAR = 0.1
DEFAULT_FAR = 100.0

Size = int | tuple[int, int]


def image_size(size: Size) -> tuple[int, int]:
    """``(height, width)`` from an int (square) or a pair; raises MdError when not positive."""
    height, width = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    if height < 1 or width < 1:
        raise MdError(f"image size must be positive, got {size!r}")
    return height, width


@dataclass(eq=False)
class Cameras:
    """A batch of pinhole cameras of any batch shape ``S``.

    :ivar view: [*S, 4, 4] world -> camera (rotation and translation, last row 0 0 0 1).
    :ivar fov: [*S] vertical field of view in radians.
    :ivar near: fragments closer than this are not drawn (triangles crossing it are dropped).
    :ivar far: fragments farther than this are not drawn.
    """

    view: torch.Tensor
    fov: torch.Tensor
    near: float = DEFAULT_NEAR
    far: float = DEFAULT_FAR

    @property
    def shape(self) -> torch.Size:
        return self.fov.shape

    @property
    def device(self) -> torch.device:
        return self.view.device

    @property
    def rotation(self) -> torch.Tensor:
        """[*S, 3, 3] world -> camera rotation."""
        return self.view[..., :3, :3]

    @property
    def translation(self) -> torch.Tensor:
        """[*S, 3] world -> camera translation."""
        return self.view[..., :3, 3]

    @property
    def eye(self) -> torch.Tensor:
        """[*S, 3] camera centres in world coordinates."""
        return -(self.rotation.transpose(-1, -2) @ self.translation[..., None])[..., 0]

    @property
    def forward(self) -> torch.Tensor:
        """[*S, 3] unit viewing direction (camera -z) in world coordinates."""
        return -self.rotation[..., 2, :]

    def __len__(self) -> int:
        return int(self.shape[0])

    def __getitem__(self, index) -> Cameras:
        return Cameras(self.view[index], self.fov[index], self.near, self.far)

    def to(self, device=None, dtype: torch.dtype | None = None) -> Cameras:
        return Cameras(
            self.view.to(device=device, dtype=dtype),
            self.fov.to(device=device, dtype=dtype),
            self.near,
            self.far,
        )

    def reshape(self, *shape: int) -> Cameras:
        return Cameras(
            self.view.reshape(*shape, 4, 4), self.fov.reshape(*shape), self.near, self.far
        )

    def expand(self, *shape: int) -> Cameras:
        return Cameras(self.view.expand(*shape, 4, 4), self.fov.expand(*shape), self.near, self.far)

    def focal(self, height: int) -> torch.Tensor:
        """[*S] focal length in pixels for images ``height`` pixels tall."""
        return (0.5 * height) / torch.tan(0.5 * self.fov)

    def intrinsics(self, size: Size) -> torch.Tensor:
        """[*S, 3, 3] pixel-space intrinsics ``K`` (for +z-forward pinhole formulas, y down)."""
        height, width = image_size(size)
        f = self.focal(height)
        k = torch.zeros(*self.shape, 3, 3, dtype=self.view.dtype, device=self.device)
        k[..., 0, 0] = f
        k[..., 1, 1] = f
        k[..., 0, 2] = 0.5 * width
        k[..., 1, 2] = 0.5 * height
        k[..., 2, 2] = 1.0
        return k

    def to_camera(self, points: torch.Tensor) -> torch.Tensor:
        """Camera-space coordinates.

        :param points: [*P, N, 3] world points; ``P`` broadcasts against the camera shape.
        :returns: [*broadcast(S, P), N, 3].
        """
        rotation = self.rotation.to(points.dtype)
        translation = self.translation.to(points.dtype)
        return points @ rotation.transpose(-1, -2) + translation[..., None, :]

    def project(self, points: torch.Tensor, size: Size | None = None) -> torch.Tensor:
        """Perspective projection with depth.

        :param points: [*P, N, 3] world points; ``P`` broadcasts against the camera shape.
        :param size: image size; without it x, y are normalised so that y = +-1 at the top and
            bottom image borders (y up).
        :returns: [*broadcast(S, P), N, 3] ``(x, y, depth)``: pixel coordinates (x right,
            y down) when ``size`` is given.
        """
        cam = self.to_camera(points)
        depth = -cam[..., 2]
        scale = 1.0 / torch.tan(0.5 * self.fov.to(points.dtype))[..., None]
        x = cam[..., 0] * scale / depth
        y = cam[..., 1] * scale / depth
        if size is None:
            return torch.stack([x, y, depth], dim=-1)
        height, width = image_size(size)
        half = 0.5 * height
        return torch.stack([0.5 * width + half * x, half - half * y, depth], dim=-1)

    def pixels(
        self, points: torch.Tensor, size: Size
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Which pixel of a ``size`` image each point falls in.

        :param points: as :meth:`project`.
        :returns: ``(pixel, depth, in_view)``, each [*broadcast(S, P), N]: the flat index
            ``row * width + col`` (clamped into the image), the depth, and whether the point
            lies inside the image and between the near and far planes.
        """
        height, width = image_size(size)
        x, y, depth = self.project(points, (height, width)).unbind(-1)
        in_view = (x >= 0) & (x < width) & (y >= 0) & (y < height)
        in_view &= (depth > self.near) & (depth < self.far)
        row = y.floor().long().clamp(0, height - 1)
        col = x.floor().long().clamp(0, width - 1)
        return row * width + col, depth, in_view


def look_at(
    eye: torch.Tensor | Sequence[float],
    target: torch.Tensor | Sequence[float] = (0.0, 0.0, 0.0),
    up: torch.Tensor | Sequence[float] = (0.0, 1.0, 0.0),
    *,
    fov_deg: float = DEFAULT_FOV_DEG,
    near: float = DEFAULT_NEAR,
    far: float = DEFAULT_FAR,
) -> Cameras:
    """Cameras at ``eye`` looking at ``target``, ``up`` pointing up in the image.

    :param eye: [*S, 3] camera centres.
    :param target: [*S, 3] or [3] points looked at.
    :param up: [*S, 3] or [3]; where it is (nearly) parallel to the viewing direction another
        axis is used instead, so cameras straight above or below still work.
    :returns: cameras of shape ``S``.
    """
    eye = torch.as_tensor(eye, dtype=torch.float32) if not torch.is_tensor(eye) else eye
    dtype = eye.dtype if eye.is_floating_point() else torch.float32
    eye = eye.to(dtype)
    target = torch.as_tensor(target, dtype=dtype, device=eye.device).expand_as(eye)
    up = torch.as_tensor(up, dtype=dtype, device=eye.device).expand_as(eye)
    back = torch.nn.functional.normalize(eye - target, dim=-1)  # camera +z
    parallel = torch.linalg.cross(up, back).norm(dim=-1, keepdim=True) < 1e-6
    fallback = torch.tensor([0.0, 0.0, 1.0], dtype=dtype, device=eye.device).expand_as(eye)
    up = torch.where(parallel, fallback, up)
    right = torch.nn.functional.normalize(torch.linalg.cross(up, back), dim=-1)
    true_up = torch.linalg.cross(back, right)
    rotation = torch.stack([right, true_up, back], dim=-2)
    view = torch.zeros(*eye.shape[:-1], 4, 4, dtype=dtype, device=eye.device)
    view[..., :3, :3] = rotation
    view[..., :3, 3] = -(rotation @ eye[..., None])[..., 0]
    view[..., 3, 3] = 1.0
    fov = torch.full(eye.shape[:-1], math.radians(fov_deg), dtype=dtype, device=eye.device)
    return Cameras(view, fov, near, far)


def random_cameras(
    n: int,
    *,
    radius: float = DEFAULT_RADIUS,
    fov_deg: float = DEFAULT_FOV_DEG,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> Cameras:
    """``n`` cameras at uniformly random points of the sphere of ``radius``, looking at the origin.

    :returns: cameras of shape [n].
    """
    directions = torch.randn(n, 3, generator=generator, device=device)
    eye = radius * torch.nn.functional.normalize(directions, dim=-1)
    return look_at(eye, fov_deg=fov_deg)


def fixed_cameras(
    n: int,
    *,
    radius: float = DEFAULT_RADIUS,
    fov_deg: float = DEFAULT_FOV_DEG,
    device: torch.device | str | None = None,
) -> Cameras:
    """``n`` cameras spread evenly over the sphere (Fibonacci lattice), looking at the origin.

    The same ``n`` always gives the same cameras, so evaluations are comparable.

    :returns: cameras of shape [n].
    """
    i = torch.arange(n, dtype=torch.float64, device=device) + 0.5
    y = 1.0 - 2.0 * i / n
    ring = torch.sqrt(1.0 - y * y)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))  # golden angle
    eye = torch.stack([ring * torch.cos(phi), y, ring * torch.sin(phi)], dim=-1)
    return look_at((radius * eye).float(), fov_deg=fov_deg)


def orbit_cameras(
    n: int,
    *,
    elevation_deg: float = 20.0,
    radius: float = DEFAULT_RADIUS,
    fov_deg: float = DEFAULT_FOV_DEG,
    device: torch.device | str | None = None,
) -> Cameras:
    """``n`` cameras on a ring at ``elevation_deg`` above the equator, as for preview turntables.

    :returns: cameras of shape [n].
    """
    azimuth = torch.arange(n, dtype=torch.float64, device=device) * (2.0 * math.pi / n)
    elevation = math.radians(elevation_deg)
    eye = torch.stack(
        [
            math.cos(elevation) * torch.sin(azimuth),
            torch.full_like(azimuth, math.sin(elevation)),
            math.cos(elevation) * torch.cos(azimuth),
        ],
        dim=-1,
    )
    return look_at((radius * eye).float(), fov_deg=fov_deg)
