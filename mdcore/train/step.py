"""The optimisation step of training a denoiser (:class:`Trainer`) and its random draws.

A step draws timesteps t uniform in [0, T), noise eps and a small global shift of the
offsets, forms x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps and minimises the mean squared
error of the predicted eps over every grid vertex and channel. Adam with a linear warm-up,
gradient clipping and an EMA of the weights follow.

Every random draw of step s is a function of ``(seed, s)``: the timesteps, noise and shifts
come from a generator seeded for the step (the whole global batch's draws, of which each
process keeps its items), and dropout reads the global generator seeded for the step and
process; the initial weights come from :func:`init_seed`. So a run stopped after k steps and
resumed redraws exactly what an uninterrupted run draws, and nothing but the step has to be
saved for it.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch
from torch import nn

from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.train import distributed
from mdcore.train.config import TrainConfig
from mdcore.train.distributed import DistInfo
from mdcore.train.ema import EMA

#: streams of :func:`derived_seed`, so that no two uses of one seed draw the same numbers
_INIT, _DRAWS, _DROPOUT, _LABELS = 0, 1, 2, 3


def derived_seed(seed: int, *parts: int) -> int:
    """A 63-bit seed mixed from ``seed`` and ``parts`` (nearby inputs give unrelated seeds)."""
    state = np.random.SeedSequence([seed, *parts]).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


def init_seed(seed: int) -> int:
    """The seed of a run's initial weights (the global generator's, while they are built)."""
    return derived_seed(seed, _INIT)


def eps_loss(predicted: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """Mean squared error over samples, vertices and channels, in float32.

    The tensors hold grid vertices only ([B, V, 4]): lattice cells that are not grid sites,
    which a lattice network computes values for, never reach the loss.
    """
    return (predicted.float() - eps).square().mean()


def shift_offsets(x0: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """``x0`` [B, V, 4] with ``shift`` [B, 3] added to every vertex's (dx, dy, dz)."""
    return torch.cat([x0[..., :1], x0[..., 1:] + shift[:, None, :]], dim=-1)


def step_draws(
    config: TrainConfig,
    num_timesteps: int,
    step: int,
    vertices: int,
    generator: torch.Generator,
    info: DistInfo,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """This process's timesteps t [b], noise [b, V, 4] and shifts [b, 3] of ``step``, on the
    generator's device: its items of the draws of the whole global batch, so that they do
    not depend on how many processes share the batch."""
    g = generator.manual_seed(derived_seed(config.seed, _DRAWS, step))
    b, device = config.batch, generator.device
    t = torch.randint(0, num_timesteps, (b,), generator=g, device=device)
    noise = torch.randn((b, vertices, 4), generator=g, device=device)
    shift = (torch.rand((b, 3), generator=g, device=device) * 2 - 1) * config.shift
    mine = slice(info.rank, None, info.world)
    return t[mine], noise[mine], shift[mine]


def dropped_labels(
    config: TrainConfig,
    num_classes: int,
    labels: torch.Tensor,
    step: int,
    generator: torch.Generator,
    info: DistInfo,
) -> torch.Tensor:
    """This process's families ``labels`` [b] of ``step`` with ``config.label_dropout`` of the
    global batch's items set to ``num_classes`` ("no family"), drawn from a stream of their
    own (the other draws of the step are those of a run without families)."""
    g = generator.manual_seed(derived_seed(config.seed, _LABELS, step))
    drop = torch.rand((config.batch,), generator=g, device=generator.device)
    drop = drop[info.rank :: info.world] < config.label_dropout
    return torch.where(drop, torch.full_like(labels, num_classes), labels)


@contextmanager
def _seeded_global_rng(seed: int, device: torch.device) -> Iterator[None]:
    """The device's global generator seeded for the block and restored after it (dropout
    draws from it, which makes its masks a function of the step)."""
    if device.type == "cuda":
        index = device.index if device.index is not None else torch.cuda.current_device()
        with torch.random.fork_rng(devices=[index]):
            torch.cuda.default_generators[index].manual_seed(seed)
            yield
        return
    with torch.random.fork_rng(devices=[]):
        torch.default_generator.manual_seed(seed)
        yield


class Trainer:
    """The optimisation step of one process.

    :param model: the denoiser (``forward(x [B, V, 4], t [B]) -> eps [B, V, 4]``), on
        ``device``; the optimiser and EMA work on it, DDP and torch.compile wrap it.
    :param schedule: the forward process.
    :param config: lr, warm-up, clipping, EMA decay, precision, compile, seed, shift, batch.
    :param info: this process among the torchrun processes (the default: the only one).
    :param channels_last: make the model's 5-D weights channels-last (NDHWC), in place, so
        the U-Net runs its lattice so; ``None``: when compiling on CUDA, where cuDNN's 3-D
        convolutions then skip their layout transposes (the paper U-Net's compiled bf16 step
        at R=64, batch 4, on an H100: 180.5 ms against 208.9 channels-first;
        docs/benchmarks.md). Eager CUDA training stays channels-first (not measured so).
    """

    def __init__(
        self,
        model: nn.Module,
        schedule: NoiseSchedule,
        config: TrainConfig,
        device: torch.device,
        info: DistInfo | None = None,
        channels_last: bool | None = None,
    ) -> None:
        if channels_last is None:
            channels_last = config.compile and device.type == "cuda"
        if channels_last:
            model.to(memory_format=torch.channels_last_3d)
        self.model = model
        self.schedule = schedule
        self.config = config
        self.device = device
        self.info = info = info or DistInfo()
        info.local_batch(config.batch)  # refuses a batch the processes cannot share evenly
        # every step has the same shapes: let cuDNN time its convolution algorithms once
        torch.backends.cudnn.benchmark = device.type == "cuda"
        runner = distributed.wrap(model, info, device)
        self.runner = torch.compile(runner) if config.compile else runner
        # fused on CUDA: one kernel for every parameter's update, not a few per tensor list
        fused = device.type == "cuda"
        self.optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, fused=fused)
        self.ema = EMA(model, config.ema_decay)
        self.generator = torch.Generator(device)

    def lr_at(self, step: int) -> float:
        """Learning rate of step ``step`` (0-based): linear warm-up, then constant."""
        if self.config.warmup == 0:
            return self.config.lr
        return self.config.lr * min(1.0, (step + 1) / self.config.warmup)

    def draws(self, step: int, vertices: int) -> tuple[torch.Tensor, ...]:
        """:func:`step_draws` of this process."""
        return step_draws(
            self.config, self.schedule.num_timesteps, step, vertices, self.generator, self.info
        )

    def loss(self, x0: torch.Tensor, step: int, labels: torch.Tensor | None = None) -> torch.Tensor:
        """The loss of ``step`` on this process's clean grids ``x0`` [b, V, 4] of families
        ``labels`` [b] int64 (a run with families; some are dropped, see
        :func:`dropped_labels`)."""
        t, noise, shift = self.draws(step, x0.shape[1])
        x_t = self.schedule.q_sample(shift_offsets(x0, shift), t, noise)
        inputs = (x_t, t)
        if labels is not None:
            num_classes = self.model.config.num_classes
            labels = dropped_labels(
                self.config, num_classes, labels, step, self.generator, self.info
            )
            inputs = (x_t, t, labels)
        seed = derived_seed(self.config.seed, _DROPOUT, step, self.info.rank)
        bf16 = self.config.precision == "bf16"
        with (
            _seeded_global_rng(seed, self.device),
            torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16),
        ):
            predicted = self.runner(*inputs)
        return eps_loss(predicted, noise)

    def step(self, x0: torch.Tensor, step: int, labels: torch.Tensor | None = None) -> torch.Tensor:
        """One optimisation step on ``x0`` [b, V, 4] (of families ``labels`` [b], if the run
        has them); returns this process's loss, detached, on the device (no host sync: the
        session reads losses back in batches)."""
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr_at(step)
        loss = self.loss(x0, step, labels)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.ema.update(self.model)
        return loss.detach()
