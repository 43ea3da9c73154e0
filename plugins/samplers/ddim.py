"""DDIM sampling (Song, Meng & Ermon 2021), registered as ``ddim``."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mdcore.diffusion.arrays import Array
from mdcore.diffusion.sampler import SamplerBase, leading_timesteps, quadratic_timesteps
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError
from mdcore.hookspecs import hookimpl

SPACINGS = {"leading": leading_timesteps, "quadratic": quadratic_timesteps}


class DDIMSampler(SamplerBase):
    """DDIM (Song et al. 2021, eq. 12). For a step from label t to the next label p
    (abar_p = 1 after the last) and x, eps [B, ...]:

        x0     = (x - sqrt(1 - abar_t) eps) / sqrt(abar_t)
        sigma  = eta sqrt((1 - abar_p) / (1 - abar_t)) sqrt(1 - abar_t / abar_p)
        x_prev = sqrt(abar_p) x0 + sqrt(1 - abar_p - sigma^2) eps + sigma z

    With clip_x0, x0 is clipped to [-1, 1] and eps is the one the clipped x0 implies.

    :param eta: 0 is deterministic (no generator needed); 1 has DDPM's posterior variance.
    :param spacing: ``leading`` (labels floor(i T / n), see
        :func:`~mdcore.diffusion.sampler.leading_timesteps`) or ``quadratic`` (dense near the
        data, as MeshDiffusion offers, see :func:`~mdcore.diffusion.sampler.quadratic_timesteps`).
    """

    #: ``auto`` picks DDIM: deterministic and good in 50-100 steps
    priority = 20

    def __init__(
        self,
        schedule: NoiseSchedule,
        *,
        eta: float = 0.0,
        spacing: str = "leading",
        clip_x0: bool = True,
    ) -> None:
        if not 0 <= eta <= 1:
            raise MdError(f"DDIM eta must be in [0, 1] (0: deterministic, 1: DDPM-like), got {eta}")
        if spacing not in SPACINGS:
            raise MdError(f"unknown DDIM spacing {spacing!r}; use one of: {', '.join(SPACINGS)}")
        self.eta = float(eta)
        self.spacing = spacing
        super().__init__(schedule, clip_x0=clip_x0)

    @property
    def deterministic(self) -> bool:
        return self.eta == 0

    def _spaced(self, num_timesteps: int, n: int) -> np.ndarray:
        return SPACINGS[self.spacing](num_timesteps, n)

    def step(
        self,
        model_output: Array,
        t: int,
        x: Array,
        *,
        noise: Array | None = None,
        generator: Any = None,
    ) -> Array:
        prev = self.prev_timestep(t)
        abar_t, abar_p = self.schedule.alpha_bar(t), self.schedule.alpha_bar(prev)
        sigma = self.eta * math.sqrt((1 - abar_p) / (1 - abar_t) * (1 - abar_t / abar_p))
        x0, eps = self.prediction(x, t, model_output)
        # max(): rounding can push 1 - abar_p - sigma^2 a hair below 0 at eta = 1
        x_prev = math.sqrt(abar_p) * x0 + math.sqrt(max(1 - abar_p - sigma**2, 0.0)) * eps
        if sigma == 0:
            return x_prev
        return x_prev + sigma * self.draw_noise(x, noise, generator)


@hookimpl
def md_register_samplers(register) -> None:
    register(
        "ddim",
        DDIMSampler,
        description="DDIM (Song et al. 2021); deterministic at eta=0, good in 50-100 steps",
    )
