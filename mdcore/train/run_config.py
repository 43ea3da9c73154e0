"""A training run's ``config.json``: what the run is, written at the top of the run folder and
into each of its checkpoints (:mod:`mdcore.train.run_folder`).

Torch-free, like the noise schedule it names, so that reading what a run holds imports no
network code.
"""

from __future__ import annotations

import dataclasses
import json
import secrets
from pathlib import Path
from typing import Any, ClassVar

from mdcore.atomic import atomic_write_text
from mdcore.config import StrictConfig
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError

CONFIG = "config.json"


def new_run_id() -> str:
    """A run's id: 16 random hex digits, made when the run starts."""
    return secrets.token_hex(8)


@dataclasses.dataclass(frozen=True)
class RunConfig(StrictConfig):
    """``config.json``: everything needed to rebuild the network and continue training.

    :ivar denoiser: registered denoiser name.
    :ivar preset: the preset the network config came from.
    :ivar model: the denoiser config (``DenoiserConfig.to_dict``).
    :ivar grid, resolution: the tet grid the network denoises.
    :ivar deform_scale: lattice steps an offset of 1 moves a vertex (from the records).
    :ivar schedule: ``NoiseSchedule.to_dict``.
    :ivar train: the training config (``TrainConfig.to_dict``).
    :ivar data: where the records came from: ``{"folder": str, "records": int}``.
    :ivar version: the md version that wrote the run.
    :ivar run_id: the run's id (:func:`new_run_id`), carried by every file of the run, so
        that a file copied in from another run is refused; empty in runs written before
        md had ids.
    :ivar step: optimisation steps in the checkpoint this config belongs to; 0 for the
        config at the top of a run folder (its checkpoints hold their steps), except in the
        flat layout of runs written before ``checkpoints/``, whose one checkpoint lies at
        the top beside it.
    :ivar families: the families a run of several dataset folders was trained on, in label
        order (the network's ``num_classes``); empty for an unconditional run (and left out of
        its file, as in runs written before md had families).
    """

    KIND: ClassVar[str] = "run config"

    denoiser: str
    preset: str
    model: dict[str, Any]
    grid: str
    resolution: int
    deform_scale: float
    schedule: dict[str, Any]
    train: dict[str, Any]
    data: dict[str, Any]
    version: str
    run_id: str = ""
    step: int = 0
    families: tuple[str, ...] = ()

    @property
    def grid_key(self) -> str:
        return f"{self.grid}-{self.resolution}"

    def describe(self) -> str:
        """``unet3d (preset tiny) on bcc-8``, as errors name a run."""
        return f"{self.denoiser} (preset {self.preset}) on {self.grid_key}"

    def noise_schedule(self) -> NoiseSchedule:
        return NoiseSchedule.from_dict(self.schedule)

    def at_step(self, step: int) -> RunConfig:
        return dataclasses.replace(self, step=step)

    def file_text(self) -> str:
        """The JSON of ``config.json``: the fields in order, ``step`` left out when it is 0
        (the top of a run folder, whose steps are its checkpoints')."""
        values = self.to_dict()
        if self.step == 0:
            del values["step"]
        if not self.families:
            del values["families"]
        return json.dumps(values, indent=2) + "\n"


def write_config(run: str | Path, config: RunConfig) -> None:
    """``RUN/config.json``, atomically: before the run's first step, and again when a resume
    changes it."""
    atomic_write_text(Path(run) / CONFIG, config.file_text())


def read_run_config(run: str | Path) -> RunConfig:
    """``RUN/config.json``, strictly (:class:`RunConfig`): the run's identity and options.

    :raises MdError: ``run`` is no folder, or holds no config.json.
    :raises mdcore.config.ConfigError: config.json does not fit :class:`RunConfig`.
    """
    path = Path(run) / CONFIG
    if not Path(run).is_dir():
        what = "is a file" if Path(run).exists() else "does not exist"
        raise MdError(f"{run} {what}: give a training run folder (md train writes one)")
    if not path.is_file():
        raise MdError(
            f"{path} is missing: {run} is not a training run folder (md train writes one)"
        )
    return RunConfig.load(path)
