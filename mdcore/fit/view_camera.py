"""``camera.json``: the camera of one depth image and the size of the image it takes.

In the grid's frame: the shape inside [-0.45, 0.45]^3 about the origin. The file's fields
are documented in docs/generation.md; reading one is strict
(:class:`~mdcore.config.StrictConfig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar

import torch

from mdcore.config import StrictConfig
from mdcore.errors import FieldError
from mdcore.fit.config import ORBIT_ELEVATION_DEG, ORBIT_VIEWS, FitConfig
from mdcore.render.cameras import DEFAULT_FAR, DEFAULT_NEAR, Cameras, look_at, orbit_cameras
from mdcore.render.sheets import MAX_VIEW_PIXELS

#: world units per step of a PNG depth image unless camera.json says otherwise
DEPTH_UNIT = 0.001


@dataclass(frozen=True)
class ViewCamera(StrictConfig):
    """``camera.json``: one look-at camera and the image it takes, in the grid's frame.

    :ivar eye: camera centre.
    :ivar target: the point it looks at (the image centre).
    :ivar up: a direction that points up in the image.
    :ivar fov_deg: vertical field of view in degrees; pixels are square.
    :ivar size: ``(height, width)`` of the depth image in pixels.
    :ivar near, far: the depth range the camera sees.
    :ivar depth_unit: world units per step of a PNG depth image (0.001: millimetres when a
        world unit is a metre).
    """

    KIND: ClassVar[str] = "camera file"
    DOCS: ClassVar[str] = "docs/generation.md"

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_deg: float
    size: tuple[int, int]
    near: float = DEFAULT_NEAR
    far: float = DEFAULT_FAR
    depth_unit: float = DEPTH_UNIT

    def __post_init__(self) -> None:
        if not 0 < self.fov_deg < 180:
            raise FieldError("fov_deg", self.fov_deg, "must be in (0, 180)")
        if self.near <= 0:
            raise FieldError("near", self.near, "must be above 0")
        if self.far <= self.near:
            raise FieldError("far", self.far, f"must be above near ({self.near})")
        if self.depth_unit <= 0:
            raise FieldError("depth_unit", self.depth_unit, "must be above 0")
        if math.dist(self.eye, self.target) == 0:
            raise FieldError("eye", self.eye, "must not be the target point")
        if min(self.size) < 1:
            raise FieldError("size", self.size, "must be at least 1 pixel each way")
        if self.size[0] * self.size[1] > MAX_VIEW_PIXELS:
            raise FieldError(
                "size",
                self.size,
                f"over the {MAX_VIEW_PIXELS:,} pixels md renders and fits a view at",
            )

    @classmethod
    def orbit(
        cls,
        view: int,
        *,
        size: int = 128,
        radius: float = FitConfig.camera_radius,
        fov_deg: float = FitConfig.camera_fov_deg,
    ) -> ViewCamera:
        """View ``view`` of :data:`ORBIT_VIEWS` on a ring at :data:`ORBIT_ELEVATION_DEG`
        about the origin (0 looks from +z; each next one 45 degrees further round +y)."""
        if not 0 <= view < ORBIT_VIEWS:
            raise FieldError("view", view, f"give 0 to {ORBIT_VIEWS - 1}")
        cameras = orbit_cameras(
            ORBIT_VIEWS, elevation_deg=ORBIT_ELEVATION_DEG, radius=radius, fov_deg=fov_deg
        )
        eye = tuple(float(v) for v in cameras.eye[view])
        return cls(eye, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), fov_deg, (size, size))

    def cameras(self, device: torch.device | str | None = None) -> Cameras:
        """The camera, shape [1]."""
        eye = torch.tensor([self.eye], dtype=torch.float32, device=device)
        return look_at(
            eye, self.target, self.up, fov_deg=self.fov_deg, near=self.near, far=self.far
        )

    def opposite(self) -> ViewCamera:
        """The camera on the other side of ``target``, looking back at it."""
        eye = tuple(2 * t - e for e, t in zip(self.eye, self.target, strict=True))
        return replace(self, eye=eye)
