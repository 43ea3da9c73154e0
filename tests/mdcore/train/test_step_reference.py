"""The training step against a hand-written reference step, and the clipping it applies.

The outcome tests of training cannot see the gradient clipping (on tiny runs the gradient norm
is under 1 in nearly every step) nor a timestep off by one between the noising and the
network. Here a reference written from what mdcore/train/step.py, ema.py and config.py say a
step does (the step's draws, the offset shift, q_sample, the MSE of eps, backward, clipping of
the global norm to ``grad_clip``, Adam with the warm-up learning rate, the EMA with its
decay warm-up) runs beside :meth:`Trainer.step` with a clip small enough to act at every step,
and every weight and EMA tensor must agree.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import pytest
import torch
from torch import nn

from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.train.config import TrainConfig
from mdcore.train.distributed import DistInfo
from mdcore.train.step import Trainer, step_draws
from tests.mdcore.train.helpers import tiny_unet

#: torch.optim.Adam's defaults, which Trainer uses
BETAS, ADAM_EPS = (0.9, 0.999), 1e-8
#: a weight's (or EMA tensor's) movement over the steps may differ from the reference's by
#: this share of it, plus the rounding of the float32 values it is stored in (an ulp of 1 is
#: 1.2e-7, 1e-4 of a move of 1e-3). Measured: up to 5e-6, where Adam divides the float32
#: noise of a small gradient entry by its own size; a wrong formula moves 1e-3 or more of it.
MOVED_RTOL = 5e-5
F32_EPS = float(torch.finfo(torch.float32).eps)
#: 3 steps: warm-up lr 1/2, 2/2 then full; EMA decays 0.1, 2/11, then the cap 0.2 (the warm-up
#: formula gives 3/12 = 0.25 there), so both branches of min(decay, (1 + u) / (10 + u)) run
CONFIG = TrainConfig(batch=2, lr=1e-3, warmup=2, grad_clip=1e-3, ema_decay=0.2, seed=7)
STEPS = 3


def started_model() -> nn.Module:
    """The tiny U-Net with its zero-initialised output layer drawn: with it at zero, every
    other weight has zero gradient at the first step and the reference would compare little."""
    _, model = tiny_unet()
    torch.manual_seed(1)
    nn.init.normal_(model.out[-1].weight, std=0.1)
    return model


def global_norm(grads: list[torch.Tensor]) -> float:
    return math.sqrt(sum(float(g.double().square().sum()) for g in grads))


class Reference:
    """One training process written out by hand, in float64 where it does arithmetic of its
    own: Adam's moments, the clipping and the EMA."""

    def __init__(self, model: nn.Module, schedule: NoiseSchedule, config: TrainConfig) -> None:
        self.model, self.schedule, self.config = model, schedule, config
        self.params = list(model.parameters())
        self.m = [torch.zeros_like(p, dtype=torch.float64) for p in self.params]
        self.v = [torch.zeros_like(p, dtype=torch.float64) for p in self.params]
        # EMA of every floating entry of the state dict (parameters and float buffers)
        self.ema = {
            name: value.detach().double().clone()
            for name, value in model.state_dict().items()
            if value.is_floating_point()
        }
        self.unclipped: list[float] = []

    def lr(self, step: int) -> float:
        # config.py: a linear warm-up from lr / warmup to lr over `warmup` steps
        return self.config.lr * min(1.0, (step + 1) / self.config.warmup)

    def loss(self, x0: torch.Tensor, step: int) -> torch.Tensor:
        t, noise, shift = step_draws(
            self.config, self.schedule.num_timesteps, step, x0.shape[1], torch.Generator(),
            DistInfo(),
        )  # fmt: skip
        shifted = x0.clone()
        shifted[..., 1:] += shift[:, None, :]  # one shift per sample, offsets only
        abar = torch.tensor(self.schedule.alphas_cumprod)[t][:, None, None]
        x_t = (abar.sqrt() * shifted.double() + (1 - abar).sqrt() * noise.double()).float()
        predicted = self.model(x_t, t)  # the network sees the label x_t was noised to
        return (predicted - noise).square().mean()

    def step(self, x0: torch.Tensor, step: int) -> None:
        grads = torch.autograd.grad(self.loss(x0, step), self.params)
        grads = [g.double() for g in grads]
        norm = global_norm(grads)
        self.unclipped.append(norm)
        # clip_grad_norm_: scale by max_norm / (norm + 1e-6) where that is below 1
        scale = min(1.0, self.config.grad_clip / (norm + 1e-6))
        k = step + 1
        b1, b2 = BETAS
        with torch.no_grad():
            for p, g, m, v in zip(self.params, grads, self.m, self.v, strict=True):
                g = g * scale
                m.mul_(b1).add_((1 - b1) * g)
                v.mul_(b2).add_((1 - b2) * g * g)
                m_hat = m / (1 - b1**k)
                v_hat = v / (1 - b2**k)
                update = self.lr(step) * m_hat / (v_hat.sqrt() + ADAM_EPS)
                p.copy_((p.double() - update).float())
            # ema.py: update u (0-based) decays by min(decay, (1 + u) / (10 + u))
            decay = min(self.config.ema_decay, (1 + step) / (10 + step))
            current = self.model.state_dict()
            for name, average in self.ema.items():
                average.mul_(decay).add_((1 - decay) * current[name].double())


def assert_moved_alike(name: str, got: torch.Tensor, want: torch.Tensor, start: torch.Tensor):
    """``got`` and ``want`` moved from ``start`` alike: compared by their movement, which is
    ~lr a step, not by their values, which a wrong update would change by a smaller share."""
    got, want, start = got.double(), want.double(), start.double()
    moved = float((want - start).norm())
    error = float((got - want).norm())
    stored = 2 * F32_EPS * float(want.norm())
    assert error <= MOVED_RTOL * moved + stored, f"{name}: {error:.3g} off a move of {moved:.3g}"


def test_three_steps_are_the_reference_steps_with_clipping_acting(data):
    model = started_model()
    start = {name: value.detach().clone() for name, value in model.state_dict().items()}
    reference = Reference(copy.deepcopy(model), NoiseSchedule(), CONFIG)
    trainer = Trainer(model, NoiseSchedule(), CONFIG, torch.device("cpu"))
    x0 = data.x[:2]
    for step in range(STEPS):
        reference.step(x0, step)
        trainer.step(x0, step)
    # the clip acted at every step, by a large factor (else clipping could be missing)
    assert min(reference.unclipped) > 10 * CONFIG.grad_clip, reference.unclipped
    assert trainer.ema.num_updates == STEPS
    params = dict(model.named_parameters())
    reference_params = dict(reference.model.named_parameters())
    assert params.keys() == reference_params.keys()
    for name, value in params.items():
        assert_moved_alike(name, value.detach(), reference_params[name].detach(), start[name])
    assert trainer.ema.weights.keys() == reference.ema.keys()
    for name, average in trainer.ema.weights.items():
        assert_moved_alike(f"ema {name}", average, reference.ema[name], start[name])
    # a copy of the weights for the EMA would be far outside the tolerance (its decay, 0.1
    # to 0.2, keeps it near them: the comparison by movement is what tells the two apart)
    weight, ema = params["out.2.weight"].detach(), trainer.ema.weights["out.2.weight"]
    assert float((ema - weight).norm()) > 1e3 * MOVED_RTOL * float(
        (weight - start["out.2.weight"]).norm()
    )


class Received:
    """The global gradient norm the optimiser receives at each step (read in a wrapper of
    ``optimizer.step``) and the unclipped one, taken from the loss by autograd beside the
    step's own backward (so it does not depend on how the step clips, or whether it does)."""

    def __init__(self, trainer: Trainer) -> None:
        self.received: list[float] = []
        self.unclipped: list[float] = []
        params = list(trainer.model.parameters())
        optimizer_step, loss = trainer.optimizer.step, trainer.loss

        def reading_step(*args, **kwargs):
            self.received.append(global_norm([p.grad for p in params if p.grad is not None]))
            return optimizer_step(*args, **kwargs)

        def reading_loss(*args, **kwargs):
            value = loss(*args, **kwargs)
            grads = torch.autograd.grad(value, params, retain_graph=True, allow_unused=True)
            self.unclipped.append(global_norm([g for g in grads if g is not None]))
            return value

        trainer.optimizer.step = reading_step
        trainer.loss = reading_loss


def test_the_optimiser_never_receives_a_gradient_norm_above_grad_clip(data):
    clipped = unclipped = 0
    for grad_clip in (1e-3, 1.5, 4.0, 1e3):
        config = dataclasses.replace(CONFIG, grad_clip=grad_clip, lr=1e-2, warmup=0)
        trainer = Trainer(started_model(), NoiseSchedule(), config, torch.device("cpu"))
        seen = Received(trainer)
        for step in range(4):
            trainer.step(data.x[step % 2 * 2 :][:2], step)
        assert len(seen.received) == len(seen.unclipped) == 4
        for got, norm in zip(seen.received, seen.unclipped, strict=True):
            assert got <= grad_clip * (1 + 1e-6)
            if norm <= grad_clip:
                assert got == pytest.approx(norm, rel=1e-6)  # left alone
                unclipped += 1
            else:
                assert got >= grad_clip * (1 - 1e-3)  # scaled to the clip, not below it
                clipped += 1
    # both cases happened, so neither branch above is vacuous
    assert clipped >= 4 and unclipped >= 4, (clipped, unclipped)
