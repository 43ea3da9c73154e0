"""One depth image as a fitting target: the first step of single-view completion.

A view says this much of a shape: along each pixel's ray, free space up to the depth the
pixel records and surface there; nothing behind that surface, nothing outside the image. The
one-view fit matches that view's depth and silhouette alone (one layer, no chamfer: the rest
of the shape is unseen), starting from a shell :data:`SHELL_STEPS` lattice steps thick behind
the visible surface.

The camera and the image size come from ``camera.json`` (:class:`ViewCamera`, documented in
docs/generation.md), in the grid's frame: the shape inside [-0.45, 0.45]^3 about the origin.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from mdcore.errors import MdError
from mdcore.fit.config import ORBIT_ELEVATION_DEG, ORBIT_VIEWS, FitConfig
from mdcore.fit.fitter import FitResult, Target, Views, make_fitter
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TetGrid
from mdcore.render.cameras import DEFAULT_FAR, DEFAULT_NEAR, Cameras, look_at, orbit_cameras
from mdcore.render.types import BACKGROUND_DEPTH

#: thickness of the starting shell behind the visible surface, in lattice steps: the widest
#: gap between the BCC lattice's planes is sqrt(2) steps, so every ray crosses a vertex in it
SHELL_STEPS = 2.0

#: world units per step of a PNG depth image unless camera.json says otherwise
DEPTH_UNIT = 0.001


@dataclass(frozen=True)
class ViewCamera:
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

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_deg: float
    size: tuple[int, int]
    near: float = DEFAULT_NEAR
    far: float = DEFAULT_FAR
    depth_unit: float = DEPTH_UNIT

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
            raise MdError(f"--view {view}: give 0 to {ORBIT_VIEWS - 1}")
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

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2) + "\n"

    @classmethod
    def from_json(cls, text: str, where: str | Path) -> ViewCamera:
        """Parse ``camera.json``; every problem is one :class:`MdError` naming the field."""
        try:
            values = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MdError(f"{where}: not JSON ({exc})") from None
        if not isinstance(values, dict):
            raise MdError(f"{where}: expected a JSON object with the camera's fields")
        known = {f.name for f in fields(cls)}
        required = ("eye", "target", "up", "fov_deg", "size")
        missing = [name for name in required if name not in values]
        unknown = sorted(set(values) - known)
        problems = [f"missing {', '.join(missing)}"] if missing else []
        problems += [f"unknown {', '.join(unknown)}"] if unknown else []
        if problems:
            raise MdError(
                f"{where}: {'; '.join(problems)}; a camera file holds eye, target, up "
                "([x, y, z] each), fov_deg, size ([height, width]) and optionally near, far, "
                "depth_unit (docs/generation.md)"
            )
        try:
            camera = cls(
                eye=_vector(values["eye"]),
                target=_vector(values["target"]),
                up=_vector(values["up"]),
                fov_deg=float(values["fov_deg"]),
                size=_size(values["size"]),
                near=float(values.get("near", DEFAULT_NEAR)),
                far=float(values.get("far", DEFAULT_FAR)),
                depth_unit=float(values.get("depth_unit", DEPTH_UNIT)),
            )
        except (TypeError, ValueError) as exc:
            raise MdError(f"{where}: {exc} (docs/generation.md lists the fields)") from None
        camera._check(where)
        return camera

    @classmethod
    def load(cls, path: str | Path) -> ViewCamera:
        path = Path(path)
        try:
            return cls.from_json(path.read_text(encoding="utf-8"), path)
        except OSError as exc:
            raise MdError(f"{path}: cannot read the camera file ({exc.strerror or exc})") from None

    def _check(self, where: str | Path) -> None:
        if not 0 < self.fov_deg < 180:
            raise MdError(f"{where}: fov_deg must be in (0, 180), got {self.fov_deg}")
        if not 0 < self.near < self.far:
            raise MdError(f"{where}: need 0 < near < far, got {self.near} and {self.far}")
        if self.depth_unit <= 0:
            raise MdError(f"{where}: depth_unit must be positive, got {self.depth_unit}")
        if math.dist(self.eye, self.target) == 0:
            raise MdError(f"{where}: eye and target are the same point")


def _vector(value) -> tuple[float, float, float]:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise ValueError(f"expected [x, y, z], got {value!r}")
    return tuple(float(v) for v in value)


def _size(value) -> tuple[int, int]:
    if not isinstance(value, list | tuple) or len(value) != 2 or min(value) < 1:
        raise ValueError(f"size must be [height, width] in pixels, got {value!r}")
    return int(value[0]), int(value[1])


@dataclass(eq=False)
class DepthView:
    """One depth image and its camera.

    :ivar camera: the camera and image size.
    :ivar depth: [H, W] view depth (along the view axis, as the renderer's),
        ``BACKGROUND_DEPTH`` where nothing is seen.
    :ivar mask: [H, W] bool, where a surface is seen.
    """

    camera: ViewCamera
    depth: torch.Tensor
    mask: torch.Tensor

    def saved_depth(self) -> np.ndarray:
        """[H, W] float32 depth with 0 where nothing is seen: what :func:`load_depth` reads
        back from a ``.npy`` file."""
        return torch.where(self.mask, self.depth, 0.0).cpu().numpy().astype(np.float32)


def render_view(mesh: Mesh, camera: ViewCamera, renderer) -> DepthView:
    """The depth image ``camera`` takes of ``mesh`` (one layer, the nearest surface)."""
    out = renderer.render(mesh, camera.cameras(mesh.verts.device), camera.size, layers=1)
    mask = out.tri_id[0, 0, 0] >= 0  # what a depth sensor gives: no antialiased coverage
    return DepthView(camera, torch.where(mask, out.depth[0, 0, 0], BACKGROUND_DEPTH), mask)


def load_depth(path: str | Path, camera: ViewCamera) -> DepthView:
    """A depth image file: ``.npy`` (float depth in world units) or ``.png`` (one grey
    channel, 8 or 16 bits, ``camera.depth_unit`` world units per step); 0, negative or
    non-finite values mean nothing is seen there."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        values = _read_npy(path)
    elif suffix == ".png":
        values = _read_png(path) * camera.depth_unit
    else:
        raise MdError(
            f"{path}: give a depth image as .npy (world units) or .png (grey, depth_unit per step)"
        )
    if values.ndim == 3 and values.shape[2] == 1:
        values = values[..., 0]
    if values.shape != camera.size:
        raise MdError(
            f"{path}: the depth image is {list(values.shape)} (height, width) but the camera "
            f"file says size {list(camera.size)}; give the image the camera took, or fix size"
        )
    depth = torch.from_numpy(np.asarray(values, dtype=np.float32))
    mask = torch.isfinite(depth) & (depth > 0)
    if not bool(mask.any()):
        raise MdError(f"{path}: the depth image sees nothing (every value is 0 or not finite)")
    return DepthView(camera, torch.where(mask, depth, BACKGROUND_DEPTH), mask)


def _read_npy(path: Path) -> np.ndarray:
    try:
        values = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise MdError(f"{path}: not a readable .npy array ({exc})") from None
    if values.dtype.kind not in "fiu":
        raise MdError(f"{path}: a depth image holds numbers, got dtype {values.dtype}")
    return values.astype(np.float64)


def _read_png(path: Path) -> np.ndarray:
    # Pillow comes with matplotlib, a dependency; PNG depth is 16-bit grey, which md's own
    # encoder does not read
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            if image.mode not in ("L", "I", "I;16", "I;16B", "I;16L"):
                raise MdError(
                    f"{path}: a depth PNG has one grey channel (8 or 16 bits), got mode "
                    f"{image.mode}"
                )
            return np.asarray(image).astype(np.float64)
    except (OSError, UnidentifiedImageError) as exc:
        raise MdError(f"{path}: not a readable PNG ({exc})") from None


def behind_surface(view: DepthView, points: torch.Tensor) -> torch.Tensor:
    """How far behind the surface the view sees each point lies, along the view axis.

    :param points: [N, 3] world points.
    :returns: [N] world units: negative in front of the seen surface (``-inf`` where the
        point's pixel sees nothing: free space all along), ``+inf`` where the view says
        nothing (outside the image or the camera's near/far range).
    """
    pixel, depth, in_view = view.camera.cameras(points.device).pixels(points, view.camera.size)
    pixel, depth, in_view = pixel[0], depth[0], in_view[0]  # one camera: [N]
    seen = view.mask.to(points.device).flatten()[pixel]
    surface = torch.where(seen, view.depth.to(points.device).flatten()[pixel], math.inf)
    return torch.where(in_view, depth - surface, math.inf)


def view_target(view: DepthView, grid: TetGrid, device: torch.device) -> Target:
    """The fitting target of one depth image: its depth and silhouette, with the starting SDF
    a shell :data:`SHELL_STEPS` lattice steps thick behind the seen surface (in lattice
    steps, clamped to [-1, 1] as the winding-number start)."""
    view = DepthView(view.camera, view.depth.to(device), view.mask.to(device))
    behind = behind_surface(view, grid.tensors(device).verts) / grid.spacing
    half = SHELL_STEPS / 2
    sdf = ((behind - half).abs() - half).clamp(-1.0, 1.0)
    views = Views(
        view.camera.cameras(device),
        view.depth[None, None],
        view.mask[None, None].float(),
    )
    return Target(mesh=None, points=None, views=views, sdf=sdf)


def fit_view(
    view: DepthView,
    grid: TetGrid,
    config: FitConfig,
    device: torch.device,
    *,
    renderer: str = "auto",
    extractor: str = "auto",
    on_step: Callable[[], None] | None = None,
) -> FitResult:
    """Fit ``grid`` to the one view (both passes of ``config``, on that view alone); the
    result's chamfer is NaN: there is no whole surface to measure against."""
    fitter = make_fitter(grid, replace(config, views=1), device, renderer, extractor)
    return fitter.fit([view_target(view, grid, fitter.device)], on_step)[0]
