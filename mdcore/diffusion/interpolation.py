"""Interpolation between the shapes of two seeds: the starting noises of both passes,
interpolated along the sphere Gaussian noise lies near (:meth:`Pipeline.interpolate
<mdcore.diffusion.pipeline.Pipeline.interpolate>` runs the frames). Torch-free."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mdcore.diffusion.arrays import Array
from mdcore.diffusion.generation import seeded_noise
from mdcore.errors import FieldError, MdError


def slerp(a: Array, b: Array, w: float) -> Array:
    """Spherical interpolation between two noise arrays of one shape, w in [0, 1].

    High-dimensional Gaussian noise lies near a sphere; the straight line between two draws
    cuts inside it (its norm dips by up to sqrt(2) halfway), where the model never saw inputs.
    The arc keeps the norm. The angle is taken over the whole arrays; opposite arrays have
    no one arc between them and are refused.
    """
    norms = math.sqrt(float((a * a).sum()) * float((b * b).sum()))
    # rounding can put the cosine of (anti)parallel arrays a hair outside [-1, 1]
    theta = math.acos(min(1.0, max(-1.0, float((a * b).sum()) / norms)))
    if theta < 1e-6:  # parallel: the arc is the line, and sin(theta) would divide by ~0
        return (1 - w) * a + w * b
    if theta > math.pi - 1e-6:
        raise MdError(
            "slerp between opposite arrays (b = -c a) is not defined: every half circle joins "
            "them; interpolate between two different draws"
        )
    # coefficients first: at w = 0 and 1 they are exactly 1 and 0, so the ends are a and b
    # themselves, bit for bit (an interpolation's end frames are then the plain samples)
    sin = math.sin(theta)
    return (math.sin((1 - w) * theta) / sin) * a + (math.sin(w * theta) / sin) * b


def frame_weights(seeds: Sequence[int], frames: int) -> np.ndarray:
    """[F] evenly spaced weights from 0 (the first seed's shape) to 1 (the second's).

    :raises FieldError: not two different seeds, or fewer than 2 frames.
    """
    if len(seeds) != 2 or seeds[0] == seeds[1]:
        raise FieldError("seeds", list(seeds), "give two different seeds, the ends")
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 2:
        raise FieldError("frames", frames, "must be an integer of at least 2, the two ends")
    return np.linspace(0.0, 1.0, frames)


def frame_noises(
    seeds: Sequence[int], weights: np.ndarray, num_verts: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(x_T [F, V, 4], x_R [F, V, 4])``: the slerp of the two seeds' noises of both passes
    (:func:`~mdcore.diffusion.generation.seeded_noise`) at each of ``weights`` [F]; weights 0
    and 1 give the seeds' own noises exactly."""
    (a_T, b_T), (a_R, b_R), _ = seeded_noise(seeds, num_verts)
    x_T = np.stack([slerp(a_T, b_T, float(w)) for w in weights])
    x_R = np.stack([slerp(a_R, b_R, float(w)) for w in weights])
    return x_T, x_R
