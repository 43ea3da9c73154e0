"""Training a denoiser: one optimisation step (:class:`Trainer`) and the run around it.

A step draws timesteps t uniform in [0, T), noise eps and a small global shift of the
offsets, forms x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps and minimises the mean squared
error of the predicted eps over every grid vertex and channel. Adam with a linear warm-up,
gradient clipping and an EMA of the weights follow.

Every random draw of step s is a function of ``(seed, s)``: the timesteps, noise and shifts
come from a generator seeded for the step (the whole global batch's draws, of which each
process keeps its items), and dropout reads the global generator seeded for the step and
process. So a run stopped after k steps and resumed redraws exactly what an uninterrupted
run draws, and nothing but the step has to be saved for it.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

import mdcore
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError
from mdcore.train import distributed
from mdcore.train.checkpoint import (
    CONFIG,
    RunConfig,
    build_model,
    load_train_state,
    read_config,
    save_checkpoint,
    write_config,
)
from mdcore.train.config import TrainConfig
from mdcore.train.data import BatchOrder, GridDataset
from mdcore.train.distributed import DistInfo
from mdcore.train.ema import EMA
from mdcore.train.logs import LogRow, MetricsLog, summary_writer_class

#: streams of :func:`derived_seed`, so that no two uses of one seed draw the same numbers
_INIT, _DRAWS, _DROPOUT = 0, 1, 2


def derived_seed(seed: int, *parts: int) -> int:
    """A 63-bit seed mixed from ``seed`` and ``parts`` (nearby inputs give unrelated seeds)."""
    state = np.random.SeedSequence([seed, *parts]).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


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

    def loss(self, x0: torch.Tensor, step: int) -> torch.Tensor:
        """The loss of ``step`` on this process's clean grids ``x0`` [b, V, 4]."""
        t, noise, shift = self.draws(step, x0.shape[1])
        x_t = self.schedule.q_sample(shift_offsets(x0, shift), t, noise)
        seed = derived_seed(self.config.seed, _DROPOUT, step, self.info.rank)
        bf16 = self.config.precision == "bf16"
        with (
            _seeded_global_rng(seed, self.device),
            torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16),
        ):
            predicted = self.runner(x_t, t)
        return eps_loss(predicted, noise)

    def step(self, x0: torch.Tensor, step: int) -> torch.Tensor:
        """One optimisation step; returns this process's loss, detached, on the device (no
        host sync: the loop reads losses back in batches)."""
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr_at(step)
        loss = self.loss(x0, step)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.ema.update(self.model)
        return loss.detach()


# the run -----------------------------------------------------------------------------


def _existing_run(run: Path) -> RunConfig | None:
    if (run / CONFIG).is_file():
        return read_config(run)
    if run.exists() and (not run.is_dir() or any(run.iterdir())):
        raise MdError(f"{run} exists and is not a training run; pass another --out")
    return None


def _check_same_run(
    run: Path,
    existing: RunConfig,
    denoiser: str,
    preset: str | None,
    data: GridDataset,
    resume: bool,
) -> None:
    name = existing.denoiser if denoiser == "auto" else denoiser
    asked_preset = existing.preset if preset is None else preset
    if (name, asked_preset) != (existing.denoiser, existing.preset):
        fix = "resume with its --denoiser and --preset" if resume else "pass another --out"
        raise MdError(
            f"{run} holds {existing.describe()} but "
            f"{name} (preset {asked_preset}) was asked for; {fix}"
        )
    if data.grid_key != existing.grid_key:
        raise MdError(
            f"records in {data.folder} are {data.grid_key} but the run is {existing.grid_key}; "
            f"train on data fitted on {existing.grid_key}, or start a new run (another --out)"
        )
    if data.deform_scale != existing.deform_scale:
        raise MdError(
            f"records in {data.folder} have deform_scale {data.deform_scale} but the run was "
            f"trained with {existing.deform_scale}; refit them or start a new run"
        )


def plan_run(
    data: GridDataset,
    run: str | Path,
    *,
    denoiser: str = "auto",
    preset: str | None = None,
    options: Mapping[str, Any] | None = None,
    device: torch.device | str = "cpu",
    resume: bool = False,
    schedule: NoiseSchedule | None = None,
) -> RunConfig:
    """The config a run in ``run`` trains with, checked against what ``run`` already holds.

    :param denoiser: a registered name, or ``auto`` (the registry's pick for ``device``; when
        resuming, the run's own).
    :param preset: the denoiser preset; ``None`` is the run's own when resuming, else the
        denoiser's default.
    :param options: :class:`TrainConfig` fields to set; the others are the run's own when
        resuming, else the defaults.
    """
    from mdcore import registry

    run = Path(run)
    options = dict(options or {})
    existing = _existing_run(run)
    if resume and existing is None:
        raise MdError(f"--resume: {run} holds no run (no {CONFIG}); drop --resume to start it")
    about_data = {"folder": str(data.folder), "records": len(data)}
    if existing is not None:
        _check_same_run(run, existing, denoiser, preset, data, resume)
        if not resume and existing.step > 0:
            raise MdError(
                f"{run} already holds {existing.describe()} at step {existing.step}; pass "
                f"--resume to continue it, or another --out"
            )
        if resume:
            train = TrainConfig.from_dict({**existing.train, **options})
            return dataclasses.replace(
                existing, train=train.to_dict(), data=about_data, version=mdcore.__version__
            )
    name = registry.pick("denoiser", denoiser, torch.device(device))
    config_class = registry.get("denoiser", name).config_class
    preset = preset or config_class.DEFAULT_PRESET
    return RunConfig(
        denoiser=name,
        preset=preset,
        model=config_class.preset(preset).to_dict(),
        grid=data.grid,
        resolution=data.resolution,
        deform_scale=data.deform_scale,
        schedule=(schedule or NoiseSchedule()).to_dict(),
        train=TrainConfig(**options).to_dict(),
        data=about_data,
        version=mdcore.__version__,
    )


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """:ivar step: steps done. :ivar loss: the last logged loss (nan if none was logged).
    :ivar seconds: training seconds of the whole run."""

    step: int
    loss: float
    seconds: float


class _Window:
    """The losses of the steps since the last metrics row, still on the device."""

    def __init__(self, first_step: int) -> None:
        self.first_step = first_step
        self.losses: list[torch.Tensor] = []
        self.began = time.perf_counter()


class TrainSession:
    """A run folder opened for training (see :func:`open_run`): the network built and
    initialised from the seed, or restored from the run's checkpoint."""

    def __init__(
        self,
        data: GridDataset,
        run: Path,
        config: RunConfig,
        device: torch.device,
        info: DistInfo,
        tensorboard: bool,
    ) -> None:
        self.data, self.run, self.config, self.device, self.info = data, run, config, device, info
        self.train_config = TrainConfig.from_dict(config.train)
        seed = self.train_config.seed
        with torch.random.fork_rng(devices=[]):
            torch.default_generator.manual_seed(derived_seed(seed, _INIT))
            grid, model = build_model(config, "cpu")
        data.check_grid(grid)
        self.grid = grid
        self.trainer = Trainer(
            model.to(device), config.noise_schedule(), self.train_config, device, info
        )
        state = self._restore() if config.step > 0 else {}
        self.seconds = float(state.get("seconds", 0.0))
        self.order = BatchOrder(len(data), self.train_config.batch, seed, info.rank, info.world)
        distributed.barrier(info)  # every process has read the run before it is written to
        self.logs = None
        self._began = time.perf_counter()
        if info.is_main:
            if config.step == 0:
                write_config(run, config)
            self.logs = MetricsLog(run, config.step, tensorboard=tensorboard)

    def _restore(self) -> dict[str, Any]:
        t = self.trainer
        return load_train_state(self.run, self.config, t.model, t.ema, t.optimizer)

    def _batch(self, step: int) -> torch.Tensor:
        """This process's clean grids of ``step``, [b, V, 4] on the device."""
        x0 = self.data.x[torch.from_numpy(self.order.indices(step))]
        if self.device.type == "cuda":
            x0 = x0.pin_memory()
        return x0.to(self.device, non_blocking=True)

    def _elapsed(self) -> float:
        return self.seconds + time.perf_counter() - self._began

    def _log(self, window: _Window, step: int) -> LogRow:
        """Read the window's losses back (all processes averaged), stop on a non-finite one,
        and append a metrics row."""
        losses = distributed.mean_over_processes(torch.stack(window.losses), self.info)
        values = losses.tolist()
        for i, value in enumerate(values):
            if not math.isfinite(value):
                self._stop(window.first_step + i + 1, value)
        seconds = time.perf_counter() - window.began
        row = LogRow(
            step=step,
            loss=sum(values) / len(values),
            lr=self.trainer.lr_at(step - 1),
            samples_per_s=len(values) * self.train_config.batch / max(seconds, 1e-9),
            seconds=self._elapsed(),
        )
        if self.logs is not None:
            self.logs.append(row)
        return row

    def _stop(self, step: int, value: float) -> None:
        saved = (
            f"the last good checkpoint (step {self.config.step}) is intact in {self.run}"
            if self.config.step > 0
            else f"no checkpoint was written to {self.run} yet"
        )
        raise MdError(
            f"loss became {value} at step {step}; {saved} (lower --lr, or resume from it)"
        )

    def _checkpoint(self, step: int) -> None:
        self.config = self.config.at_step(step)
        if self.info.is_main:
            epoch, position = self.order.position(step)
            progress = {"epoch": epoch, "position": position, "seconds": self._elapsed()}
            t = self.trainer
            save_checkpoint(self.run, self.config, t.model, t.ema, t.optimizer, progress)
            self.logs.checkpointed()
        distributed.barrier(self.info)

    def train(
        self,
        on_step: Callable[[int], None] | None = None,
        on_log: Callable[[LogRow], None] | None = None,
    ) -> TrainResult:
        """Train to ``steps``, logging and checkpointing on the way.

        A single-process run stopped by Ctrl-C or SIGTERM finishes the step it is in, writes
        a checkpoint and then raises :class:`KeyboardInterrupt`, so ``--resume`` loses
        nothing. (Under torchrun the processes could stop at different steps: there, only
        the regular checkpoints count.)

        :param on_step: called with the steps done after every step.
        :param on_log: called with every metrics row (on the main process).
        """
        cfg = self.train_config
        self._began = time.perf_counter()
        window, last = _Window(self.config.step), float("nan")
        stop = _StopRequest(enabled=self.info.world == 1)
        try:
            for step in range(self.config.step, cfg.steps):
                with stop.deferred():
                    window.losses.append(self.trainer.step(self._batch(step), step))
                done = step + 1
                if on_step is not None:
                    on_step(done)
                checkpoint = stop.requested or done % cfg.checkpoint_every == 0
                checkpoint = checkpoint or done == cfg.steps
                if done % cfg.log_every == 0 or checkpoint:
                    row = self._log(window, done)
                    last = row.loss
                    if on_log is not None and self.info.is_main:
                        on_log(row)
                    if checkpoint:
                        self._checkpoint(done)
                    window = _Window(done)  # after the checkpoint: samples/s is training only
                if stop.requested:
                    raise KeyboardInterrupt(f"stopped after step {done}, checkpoint written")
        finally:
            if self.logs is not None:
                self.logs.close()
        return TrainResult(step=self.config.step, loss=last, seconds=self._elapsed())


class _StopRequest:
    """SIGINT and SIGTERM, while a step runs, only note the request: a step cut off half-way
    would leave weights, Adam's moments and the EMA out of step with each other."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.requested = False

    def _note(self, signum, frame) -> None:
        self.requested = True

    @contextmanager
    def deferred(self) -> Iterator[None]:
        if not self.enabled:
            yield
            return
        previous = {sig: signal.signal(sig, self._note) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)


def open_run(
    data: GridDataset,
    run: str | Path,
    *,
    denoiser: str = "auto",
    preset: str | None = None,
    options: Mapping[str, Any] | None = None,
    device: torch.device | str = "cpu",
    resume: bool = False,
    tensorboard: bool = False,
    schedule: NoiseSchedule | None = None,
) -> TrainSession:
    """Plan the run (:func:`plan_run`), build or restore it, and write config.json.

    Under torchrun, call it inside :func:`mdcore.train.distributed.process_group`.
    """
    if tensorboard:
        summary_writer_class()  # a missing package fails before the run folder is made
    info = distributed.from_env()
    device = distributed.process_device(info, torch.device(device))
    config = plan_run(
        data,
        run,
        denoiser=denoiser,
        preset=preset,
        options=options,
        device=device,
        resume=resume,
        schedule=schedule,
    )
    return TrainSession(data, Path(run), config, device, info, tensorboard)


def train(data: GridDataset, run: str | Path, **kwargs: Any) -> TrainResult:
    """:func:`open_run` and train it to the end, inside the torchrun process group if any.

    :param kwargs: those of :func:`open_run`, plus ``on_step`` and ``on_log`` of
        :meth:`TrainSession.train`.
    """
    callbacks = {key: kwargs.pop(key) for key in ("on_step", "on_log") if key in kwargs}
    device = torch.device(kwargs.get("device", "cpu"))
    info = distributed.from_env()
    with distributed.process_group(info, distributed.process_device(info, device)):
        return open_run(data, run, **kwargs).train(**callbacks)
