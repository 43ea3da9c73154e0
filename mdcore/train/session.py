"""A training run: a run folder opened (:func:`open_run`) and trained to its step count, with
metrics, checkpoints and a clean stop on Ctrl-C (:func:`train` does both)."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch

from mdcore.atomic import WriteError
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError
from mdcore.train import distributed
from mdcore.train.checkpoint import build_model, load_train_state, save_checkpoint
from mdcore.train.config import TrainConfig
from mdcore.train.data import BatchOrder, GridDataset
from mdcore.train.distributed import DistInfo
from mdcore.train.logs import LogRow, MetricsLog, summary_writer_class
from mdcore.train.plan import RunPlan, plan_run
from mdcore.train.run_config import CONFIG, write_config
from mdcore.train.run_folder import clean
from mdcore.train.signals import StopRequest
from mdcore.train.step import Trainer, init_seed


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
    initialised from the seed, or restored from the checkpoint the plan resumes from; the
    run folder cleaned of what killed writers left and its config.json written.

    :ivar plan: what it trains with (:class:`~mdcore.train.plan.RunPlan`).
    :ivar config: the run's config at the last checkpoint (``step``).
    """

    def __init__(
        self,
        data: GridDataset,
        run: Path,
        plan: RunPlan,
        device: torch.device,
        info: DistInfo,
        tensorboard: bool,
    ) -> None:
        self.data, self.run, self.plan, self.device, self.info = data, run, plan, device, info
        self.config = config = plan.config
        self.train_config = TrainConfig.from_dict(config.train, run / CONFIG)
        seed = self.train_config.seed
        with torch.random.fork_rng(devices=[]):
            torch.default_generator.manual_seed(init_seed(seed))
            grid, model = build_model(run, config, "cpu")
        data.check_grid(grid)
        self.grid = grid
        self.trainer = Trainer(
            model.to(device), config.noise_schedule(), self.train_config, device, info
        )
        self.seconds = self._restore() if plan.start is not None else 0.0
        self.order = BatchOrder(len(data), self.train_config.batch, seed, info.rank, info.world)
        distributed.barrier(info)  # every process has read the run before it is written to
        self.logs = None
        self._began = time.perf_counter()
        if info.is_main:
            clean(run, tuple(damaged.folder for damaged in plan.passed))
            top = run / CONFIG
            if not top.is_file() or top.read_text(encoding="utf-8") != plan.own.file_text():
                write_config(run, plan.own)
            self.logs = MetricsLog(run, config.step, tensorboard=tensorboard)

    @property
    def done(self) -> bool:
        """The run is at its step count already: training it trains no step."""
        return self.config.step >= self.train_config.steps

    def _restore(self) -> float:
        """Restore the plan's checkpoint; returns its training seconds."""
        t, start = self.trainer, self.plan.start
        state = load_train_state(start.folder, start.config, t.model, t.ema, t.optimizer)
        return state.seconds

    def _batch(self, step: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        """This process's clean grids of ``step``, [b, V, 4] on the device, and their
        families [b] int64 (None in a run without)."""
        rows = torch.from_numpy(self.order.indices(step))
        x0, labels = self.data.x[rows], self.data.labels
        if self.device.type == "cuda":
            x0 = x0.pin_memory()
        if labels is not None:
            labels = labels[rows].to(self.device)
        return x0.to(self.device, non_blocking=True), labels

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

    def _saved(self) -> str:
        """What is left to resume from, for the error that stops the run."""
        if self.config.step > 0:
            return f"the last good checkpoint (step {self.config.step}) is intact in {self.run}"
        return f"no checkpoint was written to {self.run} yet"

    def _stop(self, step: int, value: float) -> None:
        raise MdError(
            f"loss became {value} at step {step}; {self._saved()} (lower lr, or resume from it)"
        )

    def _checkpoint(self, step: int) -> None:
        config = self.config.at_step(step)
        if self.info.is_main:
            epoch, position = self.order.position(step)
            progress = {"epoch": epoch, "position": position, "seconds": self._elapsed()}
            t, keep = self.trainer, self.train_config.keep
            save_checkpoint(self.run, config, t.model, t.ema, t.optimizer, progress, keep)
            self.config = config  # the last good checkpoint, should loss.png fail to write
            self.logs.checkpointed()
        distributed.barrier(self.info)
        self.config = config

    def train(
        self,
        on_step: Callable[[int], None] | None = None,
        on_log: Callable[[LogRow], None] | None = None,
    ) -> TrainResult:
        """Train to ``steps``, logging and checkpointing on the way.

        A single-process run stopped by Ctrl-C or SIGTERM finishes the step it is in (and the
        checkpoint it is writing), writes a checkpoint and then raises
        :class:`KeyboardInterrupt`, so resuming it loses nothing. (Under torchrun the
        processes could stop at different steps: there, only the regular checkpoints count.)

        :raises WriteError: a checkpoint or log could not be written (a full disk): one line
            that also says which checkpoint is intact.

        :param on_step: called with the steps done after every step.
        :param on_log: called with every metrics row (on the main process).
        """
        cfg = self.train_config
        self._began = time.perf_counter()
        window, last = _Window(self.config.step), float("nan")
        stop = StopRequest(enabled=self.info.world == 1)
        try:
            for step in range(self.config.step, cfg.steps):
                # the step and the checkpoint after it run whole: a signal is acted on after
                with stop.deferred():
                    x0, labels = self._batch(step)
                    window.losses.append(self.trainer.step(x0, step, labels))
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
                        window = _Window(done)  # after the checkpoint: samples/s is training's
                if stop.requested:
                    raise KeyboardInterrupt(f"stopped after step {done}, checkpoint written")
        except WriteError as exc:
            error = WriteError(f"{exc}; {self._saved()}")
            error.errno = exc.errno
            raise error from None
        finally:
            if self.logs is not None:
                self.logs.close()
        return TrainResult(step=self.config.step, loss=last, seconds=self._elapsed())


def open_run(
    data: GridDataset,
    run: str | Path,
    *,
    denoiser: str | None = None,
    preset: str | None = None,
    options: Mapping[str, Any] | None = None,
    device: torch.device | str = "cpu",
    resume: bool = False,
    tensorboard: bool = False,
    schedule: NoiseSchedule | None = None,
) -> TrainSession:
    """Plan the run (:func:`~mdcore.train.plan.plan_run`, whose parameters ``denoiser``,
    ``preset``, ``options``, ``resume`` and ``schedule`` are), build or restore it, remove
    what killed writers left in the folder (every temp file: the caller holds the folder's
    writer lock, :func:`mdcore.folder_lock.hold`, where another process could write it) and
    write config.json.

    :param device: where to train; a bare ``cuda`` is this process's GPU under torchrun.
    :param tensorboard: also write TensorBoard event files to RUN/tensorboard.

    Under torchrun, call it inside :func:`mdcore.train.distributed.process_group`.
    """
    if tensorboard:
        summary_writer_class()  # a missing package fails before the run folder is made
    info = distributed.from_env()
    device = distributed.process_device(info, torch.device(device))
    plan = plan_run(
        data,
        run,
        denoiser=denoiser,
        preset=preset,
        options=options,
        resume=resume,
        schedule=schedule,
    )
    return TrainSession(data, Path(run), plan, device, info, tensorboard)


def train(
    data: GridDataset,
    run: str | Path,
    *,
    on_start: Callable[[TrainSession], None] | None = None,
    on_step: Callable[[int], None] | None = None,
    on_log: Callable[[LogRow], None] | None = None,
    **kwargs: Any,
) -> TrainResult:
    """:func:`open_run` and train it to the end, inside the torchrun process group if any.

    :param on_start: called with the opened session before its first step, on the main
        process (a run already at its step count trains no step: ``session.done``).
    :param on_step, on_log: those of :meth:`TrainSession.train`.
    :param kwargs: those of :func:`open_run`.
    """
    device = torch.device(kwargs.get("device", "cpu"))
    info = distributed.from_env()
    with distributed.process_group(info, distributed.process_device(info, device)):
        session = open_run(data, run, **kwargs)
        if on_start is not None and info.is_main:
            on_start(session)
        return session.train(on_step=on_step, on_log=on_log)
