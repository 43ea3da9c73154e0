"""DDPM ancestral sampling (Ho et al. 2020), registered as ``ddpm``."""

from __future__ import annotations

import math
from typing import Any

from mdcore.diffusion.arrays import Array
from mdcore.diffusion.sampler import SamplerBase
from mdcore.hookspecs import hookimpl


class DDPMSampler(SamplerBase):
    """Ancestral sampling with the posterior variance beta-tilde (Ho et al. 2020, eq. 11).

    A step jumps from label t to the previous label p (p = t - 1 with n = T steps). With
    fewer steps the schedule is respaced: the jump has alpha = abar_t / abar_p and
    beta = 1 - alpha (alpha_t and beta_t themselves when n = T). For x, eps [B, ...]:

        x0     = (x - sqrt(1 - abar_t) eps) / sqrt(abar_t)      clipped to [-1, 1] if clip_x0
        mean   = sqrt(abar_p) beta / (1 - abar_t) x0 + sqrt(alpha) (1 - abar_p) / (1 - abar_t) x
        x_prev = mean + sqrt(beta (1 - abar_p) / (1 - abar_t)) z

    Unclipped, mean = (x - beta / sqrt(1 - abar_t) eps) / sqrt(alpha): eq. 11. The last step
    (p = -1, abar_p = 1) has zero variance and adds no noise.
    """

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
        alpha = abar_t / abar_p
        beta = 1 - alpha
        x0, _ = self.prediction(x, t, model_output)
        mean = (math.sqrt(abar_p) * beta / (1 - abar_t)) * x0 + (
            math.sqrt(alpha) * (1 - abar_p) / (1 - abar_t)
        ) * x
        if prev < 0:
            return mean
        sigma = math.sqrt(beta * (1 - abar_p) / (1 - abar_t))
        return mean + sigma * self.draw_noise(x, noise, generator)


@hookimpl
def md_register_samplers(register) -> None:
    register(
        "ddpm",
        DDPMSampler,
        description="DDPM ancestral sampling (Ho et al. 2020); stochastic, best with all T steps",
    )
