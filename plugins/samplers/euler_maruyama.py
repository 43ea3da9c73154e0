"""The reverse-time VP-SDE by Euler-Maruyama (Song et al. 2021), as ``euler-maruyama``."""

from __future__ import annotations

import math
from typing import Any

from mdcore.diffusion.arrays import Array
from mdcore.diffusion.sampler import SamplerBase
from mdcore.hookspecs import hookimpl


class EulerMaruyamaSampler(SamplerBase):
    """Euler-Maruyama on the reverse-time VP-SDE of the score-SDE paper (Song et al. 2021).

    The forward SDE dx = -beta(t)/2 x dt + sqrt(beta(t)) dw has the reverse
    dx = [-beta(t)/2 x - beta(t) score] dt + sqrt(beta(t)) dw-bar. On the discrete schedule,
    beta(t) dt of a step from label t to the next label p is the respaced beta of that jump,
    beta = 1 - abar_t / abar_p (beta_t itself with n = T steps; abar_p = 1 after the last), so
    any n is consistent. Stepping backward in time, for x, eps [B, ...]:

        score  = -eps / sqrt(1 - abar_t)
        x_prev = x + (beta / 2) x + beta score + sqrt(beta) z

    With clip_x0, eps is first replaced by the one implied by the x0 clipped to [-1, 1]. The
    last step adds no noise.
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
        beta = 1 - self.schedule.alpha_bar(t) / self.schedule.alpha_bar(prev)
        _, eps = self.prediction(x, t, model_output)
        score = self.schedule.eps_to_score(eps, t)
        x_prev = (1 + beta / 2) * x + beta * score
        if prev < 0:
            return x_prev
        return x_prev + math.sqrt(beta) * self.draw_noise(x, noise, generator)


@hookimpl
def md_register_samplers(register) -> None:
    register(
        "euler-maruyama",
        EulerMaruyamaSampler,
        description="Euler-Maruyama on the reverse VP-SDE (Song et al. 2021); stochastic",
    )
