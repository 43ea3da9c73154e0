"""The one generation loop: a sampler driven by any eps predictor, with masks for padding and
replacement-style conditioning. Array-generic (numpy or torch, see ``arrays``), so the torch
pipeline and the torch-free onnxruntime sampler run the same code.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mdcore.diffusion.arrays import (
    Array,
    as_mask,
    as_values,
    full_labels,
    standard_normal,
    where,
)
from mdcore.diffusion.sampler import Sampler
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError

#: ``predict_eps(x [B, V, C], t [B] int64) -> eps [B, V, C]``
PredictEps = Callable[[Array, Array], Array]


def initial_noise(
    shape: Sequence[int], *, like: Array | None = None, generator: Any = None
) -> Array:
    """x_T: a standard-normal draw of ``shape`` (e.g. [B, V, 4]) with ``like``'s kind, dtype
    and device; numpy float32 (what the exported model takes) without ``like``."""
    return standard_normal(shape, np.zeros((), np.float32) if like is None else like, generator)


def _vertex_keep(vertex_mask: Array | None, x: Array) -> Array | None:
    """``vertex_mask`` [V] as [V, 1], to broadcast over x [B, V, C]."""
    if vertex_mask is None:
        return None
    keep = as_mask(vertex_mask, x).reshape(-1, 1)
    if keep.shape[0] != x.shape[1]:
        raise MdError(
            f"vertex_mask has {keep.shape[0]} entries but x_T [B, V, C] has V = {x.shape[1]}"
        )
    return keep


def _noised_known(schedule: NoiseSchedule, known: Array, t: int, generator: Any) -> Array:
    """``known`` forward-noised to label ``t`` with a fresh draw; exactly ``known`` at t = -1."""
    if t < 0:
        return known
    return schedule.q_sample(known, t, standard_normal(known.shape, known, generator))


def generate(
    predict_eps: PredictEps,
    sampler: Sampler,
    x_T: Array,
    *,
    vertex_mask: Array | None = None,
    known: Array | None = None,
    known_mask: Array | None = None,
    free_last: int = 0,
    generator: Any = None,
    progress: Callable[[], Any] | None = None,
) -> Array:
    """Run ``sampler`` over its timesteps from the noise ``x_T`` [B, V, C] to x_0 [B, V, C].

    The caller chooses the steps (``sampler.set_timesteps(n)``) and, for torch, runs this
    under ``torch.no_grad()``.

    :param predict_eps: called once a step as ``predict_eps(x, t)`` with x [B, V, C] and t the
        step's label for every sample, int64 [B] of x's kind (a torch.long tensor on x's device
        for torch); returns the predicted eps [B, V, C].
    :param vertex_mask: [V] bool, the real vertices; x is zero elsewhere (padding, unused
        lattice sites) from the start and after every step.
    :param known: [B, V, C] values to condition on (replacement, as in shape completion).
    :param known_mask: bool, broadcastable to [B, V, C]: where ``known`` holds. Before the
        first step the known entries become ``q_sample(known, t_0, x_T)``; after each step to
        label p they are replaced by ``q_sample(known, p, z)`` with a fresh draw z (made after
        the sampler's own draw), and after the last step they equal ``known`` exactly.
    :param free_last: the last ``free_last`` steps replace nothing, so the known entries
        move with the rest and settle into agreement with it (MeshDiffusion's completion
        frees them for the last 50 of 1000 steps); 0 holds them to the end.
    :param generator: the RNG of every draw (``numpy.random.Generator`` or ``torch.Generator``);
        None uses the global one.
    :param progress: called with no arguments after every step (e.g. ``tqdm.update``).
    """
    if (known is None) != (known_mask is None):
        raise MdError(
            "replacement conditioning needs both known (values [B, V, C]) and known_mask (bool, "
            "broadcastable to [B, V, C]); pass both or neither"
        )
    keep = _vertex_keep(vertex_mask, x_T)
    timesteps = sampler.timesteps.tolist()
    if not 0 <= free_last <= len(timesteps):
        raise MdError(
            f"free_last is {free_last}, but the sampler has {len(timesteps)} steps; "
            f"give 0 to {len(timesteps)}"
        )
    replaced = len(timesteps) - free_last
    x = x_T
    if known is not None:
        known = as_values(known, x_T)
        known_mask = as_mask(known_mask, x_T)
        x = where(known_mask, sampler.schedule.q_sample(known, timesteps[0], x_T), x)
    if keep is not None:
        x = where(keep, x, 0.0)
    for i, (t, prev) in enumerate(zip(timesteps, [*timesteps[1:], -1], strict=True)):
        eps = predict_eps(x, full_labels(t, x.shape[0], x))
        x = sampler.step(eps, t, x, generator=generator)
        if known is not None and i < replaced:
            x = where(known_mask, _noised_known(sampler.schedule, known, prev, generator), x)
        if keep is not None:
            x = where(keep, x, 0.0)
        if progress is not None:
            progress()
    return x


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
