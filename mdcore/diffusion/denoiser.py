"""The denoiser contract: the network protocol, its factory, and configs with named presets.

A denoiser plugin registers a factory ``(grid, config) -> nn.Module`` whose ``forward`` maps
noisy grids ``x`` [B, V, 4] (sdf, dx, dy, dz per grid vertex) and timesteps ``t`` [B] to the
predicted noise ``eps`` [B, V, 4]. Samplers and training only ever see that shape; how a
network looks at the grid (a dense lattice, the edge graph) is its own business.

Configs are frozen :class:`~mdcore.config.StrictConfig` dataclasses (checkpoints store them
in ``config.json``), with presets (``paper``, ``small``, ``tiny``) as named field overrides.
Torch is not imported here, so ``import mdcore`` stays torch-free.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, Self, runtime_checkable

from mdcore.config import StrictConfig
from mdcore.errors import FieldError, MdError

if TYPE_CHECKING:
    import torch
    from torch import nn

    from mdcore.geometry.tetgrid import TetGrid


#: what a denoiser runs in: float32, or bf16 autocast (md train and md sample alike)
PRECISIONS = ("fp32", "bf16")


def check_precision(precision: str) -> None:
    """:raises FieldError: ``precision`` is not one of :data:`PRECISIONS`."""
    if precision not in PRECISIONS:
        raise FieldError("precision", precision, f"use one of {', '.join(PRECISIONS)}")


@dataclasses.dataclass(frozen=True)
class DenoiserConfig(StrictConfig):
    """Base of the denoiser configs: subclasses declare fields (all with defaults) and
    ``PRESETS``, a map from preset name to the field values it overrides. A run's
    config.json stores one (:meth:`~mdcore.config.StrictConfig.to_dict`)."""

    KIND: ClassVar[str] = "denoiser config"

    #: families the network is conditioned on (a label embedding of ``num_classes + 1``
    #: rows, the last one "no family"); 0: unconditional. md train sets it from the data.
    num_classes: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.num_classes, bool) or self.num_classes < 0:
            raise FieldError("num_classes", self.num_classes, "must be 0 (no families) or more")

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}
    #: the preset a factory uses when it is given no config
    DEFAULT_PRESET: ClassVar[str] = "small"

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> Self:
        """The preset ``name`` with some fields replaced, e.g. ``preset("tiny", dropout=0.1)``."""
        if name not in cls.PRESETS:
            known = ", ".join(sorted(cls.PRESETS))
            raise MdError(f"unknown {cls.__name__} preset {name!r}; known presets: {known}")
        return cls.from_dict({**cls.PRESETS[name], **overrides})

    @classmethod
    def resolve(cls, config: DenoiserConfig | None) -> Self:
        """``config`` itself, or the default preset for ``None``; another class (a subclass
        too: its fields may mean other things) is an error."""
        if config is None:
            return cls.preset(cls.DEFAULT_PRESET)
        if type(config) is not cls:
            raise MdError(
                f"expected a {cls.__name__}, got {type(config).__name__}; build one with "
                f"{cls.__name__}.preset(name) (presets: {', '.join(sorted(cls.PRESETS))})"
            )
        return config


@runtime_checkable
class Denoiser(Protocol):
    """A network that predicts the noise added to grids (an ``nn.Module`` in practice).

    :ivar config: the config it was built with.
    """

    config: DenoiserConfig

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, label: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Predict epsilon.

        :param x: [B, V, 4] float noisy (sdf, dx, dy, dz) of every grid vertex.
        :param t: [B] int64 timestep of each sample, in [0, T).
        :param label: [B] int64 family of each sample, in [0, num_classes], ``num_classes``
            meaning none (what classifier-free guidance's unconditional term reads); ``None``
            is no family for all. A network of ``num_classes`` 0 takes no label.
        :returns: [B, V, 4] the predicted noise, same dtype as ``x``.
        """
        ...


@runtime_checkable
class DenoiserFactory(Protocol):
    """What ``md_register_denoisers`` registers: called as ``factory(grid, config)``.

    :ivar config_class: the :class:`DenoiserConfig` subclass the factory accepts.
    """

    config_class: type[DenoiserConfig]

    def __call__(self, grid: TetGrid, config: DenoiserConfig | None = None) -> nn.Module:
        """A :class:`Denoiser` for ``grid``; ``config=None`` means the default preset."""
        ...
