"""Lambertian shading of rendered normals, for previews."""

from __future__ import annotations

from collections.abc import Sequence

import torch

#: directions towards the lights (length = intensity), world space
DEFAULT_LIGHTS = ((0.45, 0.75, 0.55), (-0.5, 0.25, -0.45), (0.0, -0.5, 0.2))


def shade(
    normal: torch.Tensor,
    mask: torch.Tensor,
    *,
    lights: torch.Tensor | None = None,
    forward: torch.Tensor | None = None,
    ambient: float = 0.25,
    albedo: Sequence[float] = (0.78, 0.8, 0.84),
    background: float = 1.0,
) -> torch.Tensor:
    """Lambertian shading of world normals under fixed directional lights.

    :param normal: [*S, H, W, 3] unit normals (a :class:`RenderOutput` layer).
    :param mask: [*S, H, W] coverage; blends with a flat ``background``.
    :param lights: [M, 3] or [*S, M, 3] directions towards the lights, length = intensity;
        default ``DEFAULT_LIGHTS``.
    :param forward: [*S, 3] viewing directions; when given, normals facing away from the
        camera are flipped (two-sided lighting, so open meshes show their inside lit).
    :returns: [*S, H, W, 3] RGB in [0, 1], differentiable in ``normal`` and ``mask``.
    """
    if lights is None:
        lights = torch.tensor(DEFAULT_LIGHTS)
    lights = lights.to(device=normal.device, dtype=normal.dtype)
    if forward is not None:
        facing = (normal * forward[..., None, None, :].to(normal.dtype)).sum(-1, keepdim=True)
        normal = torch.where(facing > 0, -normal, normal)
    lights = lights if lights.dim() == 2 else lights[..., None, None, :, :]
    diffuse = torch.relu((normal[..., None, :] * lights).sum(-1)).sum(-1, keepdim=True)
    colour = torch.as_tensor(albedo, dtype=normal.dtype, device=normal.device)
    lit = (colour * (ambient + diffuse)).clamp(0.0, 1.0)
    m = mask[..., None].to(normal.dtype)
    return m * lit + (1.0 - m) * background
