"""What the views a fit matches say about the sign of each grid vertex, and a loss that holds
the SDF to it.

A vertex that two views see in free space (its pixel shows background, or it lies in front
of the first surface) is outside; one that a view sees between the first two surfaces of its
ray (inside the first solid the ray crosses) is inside, unless another view sees it in free
space. The rendered losses alone give no gradient to a vertex whose sign change no view can
see, so from random signs (``--init random``) most of them never move (docs/fitting.md); this
loss reaches every vertex the views decide.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: a vertex this many lattice steps or less from a seen surface is left undecided: pass 1
#: must be free to turn the vertices next to a part thinner than a step inside, or the part
#: has no inside vertex and vanishes
MARGIN_STEPS = 1.0


def view_signs(verts: torch.Tensor, views, spacing: float) -> torch.Tensor:
    """The sign each target's views give each vertex.

    :param verts: [V, 3] world positions.
    :param views: :class:`mdcore.fit.targets.Views` with leading dims [B, K].
    :param spacing: the lattice step (world units).
    :returns: [B, V] float: +1 outside, -1 inside, 0 undecided.
    """
    margin = MARGIN_STEPS * spacing
    depth, mask = views.depth, views.mask  # [B, K, L, H, W]
    layers, height, width = depth.shape[2:]
    cameras = views.cameras
    # Every test holds over a window as wide as the margin at the nearest depth a grid vertex
    # can have (the grid fills [-0.5, 0.5]^3): a vertex beside a thin part, whose own pixel
    # shows what lies behind the part, is then not taken for free space.
    nearest_vertex = (cameras.eye.norm(dim=-1) - 0.5 * 3**0.5).clamp_min(cameras.near)
    grow = int(float((cameras.focal(height) * margin / nearest_vertex).max().ceil()))

    def window_max(image: torch.Tensor) -> torch.Tensor:  # [B, K, H, W]
        return F.max_pool2d(image.flatten(0, 1), 2 * grow + 1, 1, grow).reshape(image.shape)

    pixel, z, in_image = cameras.pixels(verts, (height, width))  # each [B, K, V]

    def at(image: torch.Tensor) -> torch.Tensor:  # [B, K, H, W] -> [B, K, V]
        return torch.gather(image.flatten(2), 2, pixel)

    nearest_first = -at(window_max(-depth[:, :, 0]))  # BACKGROUND_DEPTH where nothing is seen
    # two views must agree: a part thinner than a pixel can vanish from a view that sees it
    # edge-on, and that view alone would call the space beside it free
    votes = min(2, depth.shape[1])
    outside = (in_image & (z < nearest_first - margin)).sum(dim=1) >= votes
    if layers < 2:
        return outside.to(depth.dtype)
    solid = (mask[:, :, 0] > 0.5) & (mask[:, :, 1] > 0.5)
    whole = at(-window_max(-solid.to(depth.dtype))) > 0  # the window is all solid
    farthest_first = at(window_max(depth[:, :, 0]))
    nearest_second = -at(window_max(-depth[:, :, 1]))
    within = whole & (z > farthest_first + margin) & (z < nearest_second - margin)
    inside = (in_image & within).any(dim=1) & ~outside
    return outside.to(depth.dtype) - inside.to(depth.dtype)


def sign_loss(sdf: torch.Tensor, signs: torch.Tensor) -> torch.Tensor:
    """``relu(-sdf * sign)`` summed over the decided vertices and the batch: zero once every
    decided vertex has its sign, so it never pulls on a surface the views agree with. A sum,
    not a mean: a vertex of the wrong sign gets the same pull at every R and however many
    others are wrong, enough to outweigh the image and chamfer terms that pull the random
    start's many surfaces towards the target instead of removing them.

    :param sdf: [B, V].
    :param signs: [B, V] from :func:`view_signs`.
    :returns: scalar.
    """
    return (-sdf * signs).clamp_min(0).sum()
