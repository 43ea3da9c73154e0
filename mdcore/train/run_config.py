"""A training run's ``config.json``: what the run is and the step of its checkpoint.

Torch-free, like the noise schedule it names, so that reading what a run holds imports no
network code.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, ClassVar

from mdcore.atomic import atomic_write_text
from mdcore.config import StrictConfig
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError

CONFIG = "config.json"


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
    :ivar step: optimisation steps in the checkpoint; 0 before the first one.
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
    step: int = 0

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


def write_config(run: str | Path, config: RunConfig) -> None:
    """config.json alone, before the first step, so a run folder always says what it holds."""
    atomic_write_text(Path(run) / CONFIG, config.to_json())


def read_config(run: str | Path) -> RunConfig:
    """The config.json of the run folder ``run``, strictly (:class:`RunConfig`).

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
