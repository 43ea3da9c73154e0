"""The training options a run stores in its config.json; torch-free, so ``md train --help``
reads the defaults without importing torch."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from mdcore.config import StrictConfig
from mdcore.diffusion.denoiser import check_precision
from mdcore.errors import FieldError

#: the EMA's long-run decay unless a run sets another
DEFAULT_DECAY = 0.9999


@dataclasses.dataclass(frozen=True)
class TrainConfig(StrictConfig):
    """How to train; stored in the run's config.json. A value out of range is a
    :class:`~mdcore.errors.FieldError` naming the field.

    :ivar steps: optimisation steps of the whole run (a resumed run continues to it).
    :ivar batch: global batch, over all processes of a torchrun launch.
    :ivar lr: Adam learning rate after the warm-up.
    :ivar warmup: steps of the linear learning-rate warm-up from lr / warmup to lr.
    :ivar grad_clip: the gradients' global norm is clipped to this.
    :ivar ema_decay: long-run decay of the weight average.
    :ivar precision: ``fp32``, or ``bf16`` autocast for the network (loss and weights stay
        float32).
    :ivar compile: run the network through ``torch.compile``.
    :ivar checkpoint_every: steps between checkpoints (the last step always writes one).
    :ivar keep: checkpoints kept, the newest; older ones are removed after each checkpoint.
    :ivar log_every: steps per metrics.csv row.
    :ivar seed: seeds the initial weights, the data order and every draw.
    :ivar shift: half-width of the global offset shift (augmentation): every sample's
        offsets (dx, dy, dz) get one vector drawn uniform in [-shift, shift]^3, in offset
        units. MeshDiffusion's released training shifts the offsets of the occupied cells by
        one uniform vector in [-0.005, 0.005]^3 per sample; 0.005 is that.
    :ivar label_dropout: in a run trained on several families, the share of samples whose
        family is dropped (given as "no family"), so that one network learns the
        unconditional prediction that classifier-free guidance needs (Ho & Salimans 2022
        drop 10-20%).
    """

    KIND: ClassVar[str] = "training config"

    steps: int = 200_000
    batch: int = 16
    lr: float = 2e-4
    warmup: int = 1000
    grad_clip: float = 1.0
    ema_decay: float = DEFAULT_DECAY
    precision: str = "fp32"
    compile: bool = False
    checkpoint_every: int = 1000
    keep: int = 2
    log_every: int = 10
    seed: int = 0
    shift: float = 0.005
    label_dropout: float = 0.1

    def __post_init__(self) -> None:
        at_least = dict(steps=1, batch=1, warmup=0, checkpoint_every=1, keep=1, log_every=1)
        for name, low in at_least.items():
            if getattr(self, name) < low:
                raise FieldError(name, getattr(self, name), f"must be at least {low}")
        if self.seed < 0:
            raise FieldError("seed", self.seed, "must be 0 or more")
        for name in ("lr", "grad_clip"):
            if not getattr(self, name) > 0:
                raise FieldError(name, getattr(self, name), "must be positive")
        if not self.shift >= 0:
            raise FieldError("shift", self.shift, "must be 0 or more")
        if not 0 <= self.label_dropout < 1:
            raise FieldError("label_dropout", self.label_dropout, "must be in [0, 1)")
        if not 0 <= self.ema_decay < 1:
            raise FieldError("ema_decay", self.ema_decay, "must be in [0, 1)")
        check_precision(self.precision)
