"""From noise to clean meshes, the paper's way, array-generic (numpy or torch).

``sample_grids`` runs the generation loop, rounds the SDFs to ±1 and (refinement, on by
default) regenerates the offsets with the rounded SDFs held fixed by replacement;
``grids_to_meshes`` extracts and cleans; ``seeded_noise`` draws what a batch of seeds starts
from. :class:`~mdcore.diffusion.pipeline.Pipeline` calls these on its predictor's arrays, the
torch network's or the torch-free runtime's.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mdcore.diffusion.arrays import Array, SampleStreams, as_mask, as_values, where
from mdcore.diffusion.loop import PredictEps, generate
from mdcore.diffusion.sampler import Sampler
from mdcore.geometry.cleanup import CleanupConfig, postprocess
from mdcore.geometry.hull import close_at_hull
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TetGrid

#: ``extract(grid, sdf [B, V], positions [B, V, 3]) -> list[Mesh]``
Extract = Callable[[TetGrid, Array, Array], Sequence[Mesh]]

#: [1, 1, 4]: the SDF channel of x [B, V, 4], what refinement holds fixed
SDF_CHANNEL = np.array([True, False, False, False]).reshape(1, 1, 4)


def round_sdf(x: Array, hull: np.ndarray | None = None) -> Array:
    """x [B, V, 4] with the SDF channel rounded to ±1 (0 counts as outside: +1), and +1 at
    the vertices ``hull`` [V] bool marks (:mod:`mdcore.geometry.hull`: a closed surface)."""
    outside = x[..., :1] >= 0
    if hull is not None:
        outside = outside | as_mask(hull[:, None], x)
    return where(as_mask(SDF_CHANNEL, x), as_values(outside * 2 - 1, x), x)


def seeded_noise(
    seeds: Sequence[int], num_verts: int
) -> tuple[np.ndarray, np.ndarray, SampleStreams]:
    """The two starting noises of each sample, float32 [B, V, 4] each (x_T of the first pass
    and that of the refinement pass), and the streams of every later draw: sample i's are all
    drawn from ``numpy.random.default_rng(seeds[i])``, in that order.

    Both the torch pipeline and the torch-free runtime start from these and draw from the
    streams, so a sample depends only on its seed (not on its batch, device or framework).
    """
    streams = [np.random.default_rng(seed) for seed in seeds]
    first = [stream.standard_normal((num_verts, 4)) for stream in streams]
    second = [stream.standard_normal((num_verts, 4)) for stream in streams]
    return (
        np.stack(first).astype(np.float32),
        np.stack(second).astype(np.float32),
        SampleStreams(streams),
    )


def sample_grids(
    predict_eps: PredictEps,
    sampler: Sampler,
    x_T: Array,
    *,
    refine_noise: Array | None = None,
    hull: np.ndarray | None = None,
    known: Array | None = None,
    known_mask: Array | None = None,
    free_last: int = 0,
    generator: Any = None,
    progress: Callable[[], Any] | None = None,
) -> Array:
    """Grid states x [B, V, 4] with SDFs ±1, from the initial noise ``x_T`` [B, V, 4].

    With ``refine_noise`` (x_T of a second pass, [B, V, 4]), the same loop runs again from it
    and regenerates the offsets while the rounded SDFs are held fixed by replacement, so the
    offsets agree with the final signs (the paper's refinement). ``hull`` [V] bool (the grid's
    :meth:`~mdcore.geometry.tetgrid.TetGrid.hull_vertices`) are rounded to +1 whatever the
    loop left there, so the surface is closed before refinement fits offsets to it.
    ``generator`` feeds the stochastic steps and the replacement's forward noising.

    ``known``, ``known_mask`` and ``free_last`` condition the first pass as
    :func:`~mdcore.diffusion.loop.generate` takes them (shape completion); refinement then
    holds the known entries too, at what the first pass left there.
    """
    x = round_sdf(
        generate(
            predict_eps,
            sampler,
            x_T,
            known=known,
            known_mask=known_mask,
            free_last=free_last,
            generator=generator,
            progress=progress,
        ),
        hull,
    )
    if refine_noise is None:
        return x
    held = as_mask(SDF_CHANNEL, x)
    if known_mask is not None:
        held = held | as_mask(known_mask, x)
    return generate(
        predict_eps,
        sampler,
        refine_noise,
        known=x,
        known_mask=held,
        generator=generator,
        progress=progress,
    )


def grids_to_meshes(
    grid: TetGrid,
    x: Array,
    extract: Extract,
    *,
    deform_scale: float,
    cleanup: CleanupConfig | None = None,
) -> list[Mesh]:
    """One mesh per grid state of x [B, V, 4], closed at the grid's hull; ``cleanup`` (if
    given) removes small parts and smooths. An entry with no surface gives an empty mesh
    (callers report it)."""
    positions = grid.positions(x[..., 1:], deform_scale)
    meshes = extract(grid, close_at_hull(grid, x[..., 0]), positions)
    if cleanup is None:
        return list(meshes)
    return [postprocess(mesh, cleanup) for mesh in meshes]
