"""The one generation loop: a sampler driven by any eps predictor, with masks for padding and
replacement-style conditioning. Array-generic (numpy or torch, see ``arrays``), so the torch
pipeline and the torch-free onnxruntime sampler run the same code.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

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
from mdcore.errors import FieldError, MdError

#: ``predict_eps(x [B, V, C], t [B] int64) -> eps [B, V, C]``
PredictEps = Callable[[Array, Array], Array]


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


def check_free_last(free_last: int, steps: int) -> None:
    """:raises FieldError: ``free_last`` does not leave the known entries held for at least
    the first of ``steps`` steps (freed for all of them, nothing would hold them)."""
    if isinstance(free_last, bool) or not isinstance(free_last, int) or not 0 <= free_last < steps:
        raise FieldError(
            "free_last",
            free_last,
            f"must be 0 to {steps - 1}: fewer than the {steps} steps, or nothing holds the "
            "known entries (MeshDiffusion frees the last 50 of 1000)",
        )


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
    :param free_last: the last ``free_last`` steps (fewer than all) replace nothing, so the
        known entries move with the rest and settle into agreement with it (MeshDiffusion's
        completion frees them for the last 50 of 1000 steps); 0 holds them to the end.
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
    check_free_last(free_last, len(timesteps))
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
        if tuple(eps.shape) != tuple(x.shape):  # host metadata: no device sync
            raise MdError(
                f"the network returned eps {list(eps.shape)} for x {list(x.shape)} at step "
                f"{i + 1} of {len(timesteps)}: it is no denoiser of this grid's [B, V, C]"
            )
        x = sampler.step(eps, t, x, generator=generator)
        if known is not None and i < replaced:
            x = where(known_mask, _noised_known(sampler.schedule, known, prev, generator), x)
        if keep is not None:
            x = where(keep, x, 0.0)
        if progress is not None:
            progress()
    return x
