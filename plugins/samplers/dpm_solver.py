"""DPM-Solver++ 2M (Lu et al. 2022), registered as ``dpm-solver-pp`` (names are kebab-case)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from md_plugins.samplers.ddim import SPACINGS
from mdcore.diffusion.arrays import Array
from mdcore.diffusion.sampler import SamplerBase
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError
from mdcore.hookspecs import hookimpl


def half_log_snr(abar: float) -> float:
    """lambda = log(alpha / sigma) with alpha = sqrt(abar), sigma = sqrt(1 - abar); abar < 1."""
    return 0.5 * math.log(abar / (1 - abar))


class DPMSolverPlusPlusSampler(SamplerBase):
    """DPM-Solver++ 2M: the multistep second-order solver of the diffusion ODE in its data
    prediction x0 (Lu et al. 2022, "DPM-Solver++", Algorithm 2). With alpha = sqrt(abar),
    sigma = sqrt(1 - abar) and lambda = log(alpha / sigma), a step from label t to the next
    label p, h = lambda_p - lambda_t, and x, eps [B, ...]:

        x0     = (x - sigma_t eps) / alpha_t          clipped to [-1, 1] if clip_x0
        first order (DDIM at eta 0):
        x_prev = (sigma_p / sigma_t) x - alpha_p (exp(-h) - 1) x0
        second order, with x0_q of the previous step (from label q), r = (lambda_t - lambda_q) / h:
        D      = (1 + 1/(2r)) x0 - (1/(2r)) x0_q
        x_prev = (sigma_p / sigma_t) x - alpha_p (exp(-h) - 1) D

    Clipping x0 is DPM-Solver++'s thresholding: every extrapolation starts from x0s in the
    data range.

    Of the n steps, numbered 1..n (:attr:`step_orders`), these are first order and all others
    second order:

    * step 1: there is no previous x0 yet;
    * step n, onto clean data (label -1): sigma_p = 0 and lambda_p = +inf, so h is infinite
      and the 2M correction (h / (2 (lambda_t - lambda_q))) (x0 - x0_q) unbounded, while the
      first-order step is exact there: it returns x0 itself;
    * with ``lower_order_final``, step n - 1, into the last label (label 0 in both spacings,
      sigma = 0.01), at every n.

    Steps n - 1 and n together do what diffusers' last step does with its default
    ``final_sigmas_type="zero"``: one first-order step from its last label to the data, at
    every step count. Its rule of lowering only below 15 steps belongs to its other ending
    (``"sigma_min"``, which stops at label 0's sigma), and it does not suit the leading
    spacing: at 20 steps a 2M step from label 50 into label 0 extrapolates over h = 2.9 from
    a previous step of h = 0.67 (r = 0.23) and leaves a Gaussian's std 23% too large, where
    the first-order step leaves it 4% too small.

    The solver keeps the previous step's x0 and lambda. A step at ``timesteps[0]`` starts a
    pass afresh, as does :meth:`set_timesteps`, so a second pass (refinement) or the next
    batch never extrapolates from the last one; any other step must be at the label after
    the previous step's.

    :param spacing: ``leading`` or ``quadratic``, as for DDIM
        (:class:`~md_plugins.samplers.ddim.DDIMSampler`).
    :param lower_order_final: make the step into the last label first order (see above);
        False runs it second order (diffusers' ``"sigma_min"`` ending with its
        ``lower_order_final`` off).
    """

    #: above DDIM's 20: ``auto`` picks it; 10 steps scored within noise of DDIM 100 on the
    #: 101-chair benchmark (docs/generation.md, "Few steps")
    priority = 30

    #: no step adds noise: a sample is a smooth function of its starting noise
    deterministic = True

    def __init__(
        self,
        schedule: NoiseSchedule,
        *,
        spacing: str = "leading",
        clip_x0: bool = True,
        lower_order_final: bool = True,
    ) -> None:
        if spacing not in SPACINGS:
            raise MdError(
                f"unknown DPM-Solver++ spacing {spacing!r}; use one of: {', '.join(SPACINGS)}"
            )
        if not isinstance(lower_order_final, bool):
            raise MdError(f"lower_order_final must be true or false, got {lower_order_final!r}")
        self.spacing = spacing
        self.lower_order_final = lower_order_final
        super().__init__(schedule, clip_x0=clip_x0)

    def _spaced(self, num_timesteps: int, n: int) -> np.ndarray:
        return SPACINGS[self.spacing](num_timesteps, n)

    def set_timesteps(self, n: int) -> None:
        super().set_timesteps(n)
        labels = self.timesteps.tolist()
        orders = [2] * len(labels)
        if self.lower_order_final and len(labels) >= 2:
            orders[-2] = 1
        orders[0] = orders[-1] = 1
        self._orders = tuple(orders)
        self._index = {t: i for i, t in enumerate(labels)}
        # (index of the last step, its lambda, its x0); None before a pass and after one
        self._history: tuple[int, float, Array] | None = None

    @property
    def step_orders(self) -> tuple[int, ...]:
        """The order (1 or 2) of the step at each label of ``timesteps``."""
        return self._orders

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
        i = self._index[int(t)]
        if i > 0 and (self._history is None or self._history[0] != i - 1):
            raise MdError(self._out_of_order(int(t)))
        x0, _ = self.prediction(x, t, model_output)
        if prev < 0:
            self._history = None
            return x0
        abar_t, abar_p = self.schedule.alpha_bar(t), self.schedule.alpha_bar(prev)
        lambda_t = half_log_snr(abar_t)
        h = half_log_snr(abar_p) - lambda_t
        # -expm1(-h) = 1 - exp(-h) without the cancellation of small h (many steps)
        c = math.sqrt(abar_p) * -math.expm1(-h)
        x_prev = math.sqrt((1 - abar_p) / (1 - abar_t)) * x
        if self._orders[i] == 1:
            x_prev = x_prev + c * x0
        else:
            _, lambda_q, x0_q = self._history
            k = h / (2 * (lambda_t - lambda_q))  # 1/(2r)
            x_prev = x_prev + (c * (1 + k)) * x0 - (c * k) * x0_q
        self._history = (i, lambda_t, x0)
        return x_prev

    def _out_of_order(self, t: int) -> str:
        labels = self.timesteps
        if self._history is None:
            expected = f"a pass starts at timesteps[0] = {labels[0]}"
        else:
            last = self._history[0]
            expected = f"the step after label {labels[last]} is at {labels[last + 1]}"
        return (
            f"DPM-Solver++ got a step at label {t}, but {expected}: it extrapolates from its "
            "previous step, so step through sampler.timesteps in order"
        )


@hookimpl
def md_register_samplers(register) -> None:
    register(
        "dpm-solver-pp",
        DPMSolverPlusPlusSampler,
        description="DPM-Solver++ 2M (Lu et al. 2022); deterministic, for few steps (10-25)",
    )
