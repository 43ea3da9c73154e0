"""The sampler contract, the timestep spacings, and what every built-in sampler shares.

A sampler walks the reverse process over the labels in ``timesteps`` (descending). One
``step`` moves x from the noise level of label t to that of the next label in ``timesteps``,
or to clean data after the last one (label -1, abar = 1). Steps are arithmetic with Python-float
coefficients, so x may be a numpy array or a torch tensor of any shape, e.g. x [B, V, 4], and
keeps its dtype and device.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from mdcore.diffusion.arrays import Array, standard_normal
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import FieldError, MdError


@runtime_checkable
class Sampler(Protocol):
    """What the generation loop needs of a sampler (the diffusers scheduler contract)."""

    schedule: NoiseSchedule

    @property
    def timesteps(self) -> np.ndarray:
        """Labels to step through, int64 [n], descending, in [0, T)."""
        ...

    @property
    def deterministic(self) -> bool:
        """Whether ``step`` adds no noise, so a sample is a smooth function of its starting
        noise (interpolation needs that). A sampler without the property counts as
        stochastic."""
        ...

    def set_timesteps(self, n: int) -> None:
        """Use ``n`` steps (1 <= n <= T) from now on."""
        ...

    def step(
        self,
        model_output: Array,
        t: int,
        x: Array,
        *,
        noise: Array | None = None,
        generator: Any = None,
    ) -> Array:
        """x [B, ...] (e.g. [B, V, 4]) at label ``t`` -> x at the next label.

        :param model_output: the predicted eps, x's shape.
        :param noise: the standard-normal draw (x's shape) a stochastic step adds; drawn from
            ``generator`` (numpy or torch, matching x; None: the global RNG) when None.
        """
        ...


def leading_timesteps(num_timesteps: int, n: int) -> np.ndarray:
    """floor(i T / n) for i = n-1 .. 0, int64 [n] descending.

    Evenly spread even when n does not divide T; always ends at 0, and starts at
    floor((n-1) T / n) (980 for T = 1000, n = 50; 996 for n = 300), not at T - 1.
    """
    return (np.arange(n, dtype=np.int64) * num_timesteps // n)[::-1].copy()


def quadratic_timesteps(num_timesteps: int, n: int) -> np.ndarray:
    """int((i sqrt(0.8 T) / (n-1))^2) for i = n-1 .. 0, as MeshDiffusion offers; int64 [n].

    Dense near the data, sparse near pure noise, topping out at 0.8 T. For many steps the
    first few labels would repeat (0, 0, 0, 1, ...); each is raised to one above its
    predecessor, so the labels stay distinct and there are exactly n of them.
    """
    squares = np.linspace(0, np.sqrt(0.8 * num_timesteps), n) ** 2
    offsets = np.arange(n, dtype=np.int64)
    labels = np.maximum.accumulate(squares.astype(np.int64) - offsets) + offsets
    return labels[::-1].copy()


class SamplerBase:
    """Schedule, timesteps and the prediction and noise plumbing that every sampler shares.

    Subclasses write ``step``; they may override ``_spaced`` to choose other labels.

    :param clip_x0: clip the predicted x0 to [-1, 1] (the data range: sdf and offsets) and
        step with the eps that the clipped x0 implies.
    """

    def __init__(self, schedule: NoiseSchedule, *, clip_x0: bool = True) -> None:
        self.schedule = schedule
        self.clip_x0 = clip_x0
        self.set_timesteps(schedule.num_timesteps)

    @property
    def timesteps(self) -> np.ndarray:
        return self._timesteps

    #: every built-in sampler but DDIM at eta 0 adds noise at each step
    deterministic = False

    def set_timesteps(self, n: int) -> None:
        T = self.schedule.num_timesteps
        if not isinstance(n, int | np.integer) or isinstance(n, bool) or not 1 <= n <= T:
            raise FieldError("steps", n, f"must be an integer in [1, {T}], the schedule's T")
        labels = self._spaced(T, int(n))
        labels.setflags(write=False)
        self._timesteps = labels
        self._prev = dict(zip(labels.tolist(), [*labels[1:].tolist(), -1], strict=True))

    def _spaced(self, num_timesteps: int, n: int) -> np.ndarray:
        return leading_timesteps(num_timesteps, n)

    def prev_timestep(self, t: int) -> int:
        """The label a step from ``t`` lands on; -1 after the last one."""
        try:
            return self._prev[int(t)]
        except KeyError:
            raise MdError(
                f"timestep {t} is not one of this sampler's {len(self._prev)} timesteps; step "
                "through sampler.timesteps (after set_timesteps(n))"
            ) from None

    def prediction(self, x: Array, t: int, eps: Array) -> tuple[Array, Array]:
        """(x0, eps) predicted at label ``t`` from the model's eps, x0 clipped if ``clip_x0``."""
        x0 = self.schedule.eps_to_x0(x, t, eps)
        if not self.clip_x0:
            return x0, eps
        x0 = x0.clip(-1.0, 1.0)
        return x0, self.schedule.x0_to_eps(x, t, x0)

    def draw_noise(self, x: Array, noise: Array | None, generator: Any) -> Array:
        """``noise`` if given (checked to be x's shape), else a draw from ``generator``."""
        if noise is None:
            return standard_normal(x.shape, x, generator)
        if tuple(noise.shape) != tuple(x.shape):
            raise MdError(f"noise has shape {tuple(noise.shape)}; it must match x {tuple(x.shape)}")
        return noise


def build_sampler(
    name: str,
    factory: Callable[..., Sampler],
    schedule: NoiseSchedule,
    options: Mapping[str, Any],
) -> Sampler:
    """The sampler ``factory`` (registered as ``name``) over ``schedule`` with ``options``
    (e.g. DDIM's ``eta``).

    :raises FieldError: the sampler takes no option of that name.
    """
    parameters = inspect.signature(factory).parameters
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        for key, value in options.items():
            if key not in parameters:
                raise FieldError(key, value, f"does not apply to the {name} sampler; drop it")
    return factory(schedule, **options)
