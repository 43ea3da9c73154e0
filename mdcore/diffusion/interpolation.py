"""Interpolation between the shapes of two seeds: DDIM with eta 0 from spherically
interpolated starting noises (both passes' noises, so refinement follows along)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from mdcore.diffusion.generation import seeded_noise
from mdcore.diffusion.loop import slerp
from mdcore.diffusion.sampling import Pipeline, SampleConfig
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TetGrid


@dataclass(eq=False)
class Frame:
    """One step of an interpolation: its weight (0 at the first seed, 1 at the second),
    grid state x [V, 4] (SDFs ±1), mesh and time."""

    index: int
    weight: float
    x: torch.Tensor
    mesh: Mesh
    seconds: float


def frame_noises(
    seeds: Sequence[int], frames: int, num_verts: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(weights [F], x_T [F, V, 4], x_R [F, V, 4])``: evenly spaced weights from 0 to 1 and
    the slerp of the two seeds' noises (:func:`~mdcore.diffusion.generation.seeded_noise`) at
    each; the end frames hold the seeds' own noises exactly."""
    if len(seeds) != 2 or frames < 2:
        raise MdError("an interpolation needs two seeds and at least 2 frames")
    (a_T, b_T), (a_R, b_R), _ = seeded_noise(seeds, num_verts)
    weights = np.linspace(0.0, 1.0, frames)
    x_T = np.stack([slerp(a_T, b_T, float(w)) for w in weights])
    x_R = np.stack([slerp(a_R, b_R, float(w)) for w in weights])
    return weights, x_T, x_R


def interpolate(
    model: torch.nn.Module,
    grid: TetGrid,
    schedule: NoiseSchedule,
    seeds: Sequence[int],
    frames: int,
    config: SampleConfig,
    *,
    deform_scale: float,
    device: torch.device,
    on_step: Callable[[], Any] | None = None,
) -> list[Frame]:
    """``frames`` shapes from the first seed's to the second's, with ``config``'s steps,
    refinement and clean-up; the sampler is DDIM with eta 0 whatever ``config`` names, so a
    frame is a smooth function of its noise.

    Each frame runs alone, and refinement's replacement noise (its one random draw) comes
    from the nearer end's seed's stream, so the end frames are exactly ``md sample``'s shapes of the
    two seeds.
    """
    config = replace(config, sampler="ddim", options=(("eta", 0.0),))
    pipeline = Pipeline(model, grid, schedule, config, deform_scale=deform_scale, device=device)
    weights, x_T, x_R = frame_noises(seeds, frames, grid.num_verts)
    result = []
    for index, weight in enumerate(weights):
        began = time.perf_counter()
        _, _, streams = seeded_noise([seeds[0] if weight < 0.5 else seeds[1]], grid.num_verts)
        x, (mesh,) = pipeline.run(
            x_T[index : index + 1], x_R[index : index + 1], streams, on_step=on_step
        )
        result.append(Frame(index, float(weight), x[0], mesh, time.perf_counter() - began))
    return result
