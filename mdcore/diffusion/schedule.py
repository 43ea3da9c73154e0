"""The noise schedule of the forward process and the conversions between what a model predicts.

Timesteps are integer labels t in [0, T): label t is the noise level after t + 1 noising steps,
x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps with abar_t = prod_{s <= t} (1 - beta_s). Every
method takes numpy arrays or torch tensors (x [B, ...], e.g. [B, V, 4]) with t an int or
labels [B], one per sample; tables are numpy float64.
"""

from __future__ import annotations

import dataclasses
import math
from functools import cached_property
from typing import Any, ClassVar

import numpy as np

from mdcore.config import StrictConfig
from mdcore.diffusion.arrays import Array, coefficient
from mdcore.errors import MdError

KINDS: tuple[str, ...] = ("linear", "cosine")
#: offset s of the cosine schedule (Nichol & Dhariwal 2021), keeps beta_0 from vanishing
COSINE_OFFSET = 0.008
#: cap on cosine betas: abar reaches 0 at the end, which would make the last beta 1
COSINE_MAX_BETA = 0.999


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _linear_betas(beta_start: float, beta_end: float, num_timesteps: int) -> np.ndarray:
    return np.linspace(beta_start, beta_end, num_timesteps, dtype=np.float64)


def _cosine_betas(num_timesteps: int) -> np.ndarray:
    phase = (np.arange(num_timesteps + 1, dtype=np.float64) / num_timesteps + COSINE_OFFSET) / (
        1 + COSINE_OFFSET
    )
    f = np.cos(phase * math.pi / 2) ** 2
    return np.minimum(1 - f[1:] / f[:-1], COSINE_MAX_BETA)


def _readonly(table: np.ndarray) -> np.ndarray:
    # Tables are cached and shared by every sampler: nobody may edit them in place.
    table.setflags(write=False)
    return table


@dataclasses.dataclass(frozen=True)
class NoiseSchedule(StrictConfig):
    """Betas of the forward process and the tables derived from them.

    :param kind: ``linear`` (betas evenly spaced from ``beta_start`` to ``beta_end``) or
        ``cosine`` (Nichol & Dhariwal 2021, s = 0.008, betas capped at 0.999; ``beta_start``
        and ``beta_end`` are then unused).
    :param num_timesteps: T, the number of noise levels.

    Stored in a run's config.json and an export's model.json
    (:class:`~mdcore.config.StrictConfig`).
    """

    KIND: ClassVar[str] = "noise schedule"

    kind: str = "linear"
    num_timesteps: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 0.02

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise MdError(f"unknown noise schedule {self.kind!r}; use one of: {', '.join(KINDS)}")
        if not isinstance(self.num_timesteps, int) or isinstance(self.num_timesteps, bool):
            raise MdError(f"num_timesteps must be an integer, got {self.num_timesteps!r}")
        if self.num_timesteps < 1:
            raise MdError(f"num_timesteps must be at least 1, got {self.num_timesteps}")
        if not (_is_number(self.beta_start) and _is_number(self.beta_end)):
            raise MdError(
                f"beta_start and beta_end must be numbers, got {self.beta_start!r} and "
                f"{self.beta_end!r}"
            )
        if self.kind == "linear" and not 0 < self.beta_start <= self.beta_end < 1:
            raise MdError(
                "linear betas need 0 < beta_start <= beta_end < 1, got "
                f"beta_start={self.beta_start}, beta_end={self.beta_end}"
            )

    # tables [T], float64 ---------------------------------------------------------------

    @cached_property
    def betas(self) -> np.ndarray:
        if self.kind == "cosine":
            return _readonly(_cosine_betas(self.num_timesteps))
        return _readonly(_linear_betas(self.beta_start, self.beta_end, self.num_timesteps))

    @cached_property
    def alphas(self) -> np.ndarray:
        return _readonly(1 - self.betas)

    @cached_property
    def alphas_cumprod(self) -> np.ndarray:
        """abar_t."""
        return _readonly(np.cumprod(self.alphas))

    @cached_property
    def sqrt_alphas_cumprod(self) -> np.ndarray:
        return _readonly(np.sqrt(self.alphas_cumprod))

    @cached_property
    def sqrt_one_minus_alphas_cumprod(self) -> np.ndarray:
        return _readonly(np.sqrt(1 - self.alphas_cumprod))

    def alpha_bar(self, t: int) -> float:
        """abar at label ``t``; label -1 (clean data, before any noise) gives 1."""
        if not -1 <= t < self.num_timesteps:
            raise MdError(f"timestep {t} is outside [-1, {self.num_timesteps})")
        return 1.0 if t < 0 else float(self.alphas_cumprod[t])

    # conversions, x [B, ...] and t an int or labels [B] ------------------------------

    def q_sample(self, x0: Array, t: Any, noise: Array) -> Array:
        """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise; all three arrays [B, ...]."""
        return (
            coefficient(self.sqrt_alphas_cumprod, t, x0) * x0
            + coefficient(self.sqrt_one_minus_alphas_cumprod, t, x0) * noise
        )

    def eps_to_x0(self, x_t: Array, t: Any, eps: Array) -> Array:
        """The x0 that ``eps`` implies: (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t)."""
        return (x_t - coefficient(self.sqrt_one_minus_alphas_cumprod, t, x_t) * eps) / coefficient(
            self.sqrt_alphas_cumprod, t, x_t
        )

    def x0_to_eps(self, x_t: Array, t: Any, x0: Array) -> Array:
        """The eps that ``x0`` implies: (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t)."""
        return (x_t - coefficient(self.sqrt_alphas_cumprod, t, x_t) * x0) / coefficient(
            self.sqrt_one_minus_alphas_cumprod, t, x_t
        )

    def eps_to_score(self, eps: Array, t: Any) -> Array:
        """grad log p_t(x_t) = -eps / sqrt(1 - abar_t)."""
        return -eps / coefficient(self.sqrt_one_minus_alphas_cumprod, t, eps)
