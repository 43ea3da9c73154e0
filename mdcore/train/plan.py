"""What a run in a folder trains with: a new run's config, or the one the folder holds with
the options a resume changes and the checkpoint it resumes from, checked against the records
and the denoiser asked for."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import mdcore
from mdcore import components
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import FieldError, MdError
from mdcore.train.config import TrainConfig
from mdcore.train.data import GridDataset
from mdcore.train.run_config import CONFIG, RunConfig, new_run_id, read_run_config
from mdcore.train.run_folder import Damaged, Found, is_leftover, survey


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """What a run in a folder trains with.

    :ivar config: the run's config; ``step``: where training starts (the checkpoint it
        resumes from, or 0).
    :ivar own: what ``RUN/config.json`` holds while it trains (written where the file
        differs: a new run, a resume that changes options).
    :ivar start: the checkpoint it resumes from; ``None``: it starts at step 0.
    :ivar passed: checkpoint folders that are not whole, newest first: newer ones a resume
        passed over, or all of them when no whole one is left. Training removes them.
    """

    config: RunConfig
    own: RunConfig
    start: Found | None = None
    passed: tuple[Damaged, ...] = ()


def _existing_run(run: Path) -> RunConfig | None:
    if (run / CONFIG).is_file():
        return read_run_config(run)
    holds = run.is_dir() and any(not is_leftover(p.name) for p in run.iterdir())
    if run.exists() and (not run.is_dir() or holds):
        raise MdError(f"{run} exists and is not a training run; give another run folder")
    return None


def _check_same_run(
    run: Path,
    existing: RunConfig,
    denoiser: str | None,
    preset: str | None,
    data: GridDataset,
    resume: bool,
) -> None:
    name = existing.denoiser if denoiser is None else denoiser
    asked_preset = existing.preset if preset is None else preset
    if (name, asked_preset) != (existing.denoiser, existing.preset):
        fix = "resume it with its own denoiser and preset" if resume else "give another run folder"
        raise MdError(
            f"{run} holds {existing.describe()} but "
            f"{name} (preset {asked_preset}) was asked for; {fix}"
        )
    if data.grid_key != existing.grid_key:
        raise MdError(
            f"records in {data.folder} are {data.grid_key} but the run is {existing.grid_key}; "
            f"train on data fitted on {existing.grid_key}, or start a new run in another folder"
        )
    if data.families != existing.families:
        had = ", ".join(existing.families) or "no families (one folder)"
        given = ", ".join(data.families) or "no families (one folder)"
        raise MdError(
            f"{run} was trained on {had} but the data given has {given}; give the run's "
            f"dataset folders in that order, or start a new run in another folder"
        )
    if data.deform_scale != existing.deform_scale:
        raise MdError(
            f"records in {data.folder} have deform_scale {data.deform_scale} but the run was "
            f"trained with {existing.deform_scale}; refit them or start a new run"
        )


def _resumed(run: Path, existing: RunConfig, options: Mapping[str, Any]) -> dict[str, Any]:
    """The run's training config with ``options`` set: a bad value of the file names the
    file, a bad option is the caller's :class:`FieldError`."""
    own = TrainConfig.from_dict(existing.train, run / CONFIG)
    return TrainConfig.from_dict({**own.to_dict(), **options}).to_dict()


def _new_run(
    run: Path,
    data: GridDataset,
    denoiser: str | None,
    preset: str | None,
    options: Mapping[str, Any],
    schedule: NoiseSchedule | None,
) -> RunConfig:
    if denoiser is None:
        raise FieldError(
            "denoiser", None, "a new run needs the name of a registered denoiser (e.g. unet3d)"
        )
    # the name the new run's config.json will record, looked up as every reader of it does
    factory = components.named("denoiser", denoiser, where=f"the new run in {run}")
    config_class = factory.config_class
    preset = preset or config_class.DEFAULT_PRESET
    return RunConfig(
        denoiser=denoiser,
        preset=preset,
        model=config_class.preset(preset, num_classes=len(data.families)).to_dict(),
        grid=data.grid,
        resolution=data.resolution,
        deform_scale=data.deform_scale,
        schedule=(schedule or NoiseSchedule()).to_dict(),
        train=TrainConfig.from_dict(options).to_dict(),
        data=data.source(),
        version=mdcore.__version__,
        run_id=new_run_id(),
        families=data.families,
    )


def plan_run(
    data: GridDataset,
    run: str | Path,
    *,
    denoiser: str | None = None,
    preset: str | None = None,
    options: Mapping[str, Any] | None = None,
    resume: bool = False,
    schedule: NoiseSchedule | None = None,
) -> RunPlan:
    """What a run in ``run`` trains with, checked against what ``run`` already holds; reads
    the folder, writes nothing.

    :param denoiser: a registered denoiser's name; ``None``: the run's own when resuming (a
        new run needs a name: the caller resolves ``auto`` choices).
    :param preset: the denoiser preset; ``None`` is the run's own when resuming, else the
        denoiser's default.
    :param options: :class:`TrainConfig` fields to set; the others are the run's own when
        resuming, else the defaults.
    :param resume: continue the run ``run`` holds from its newest whole checkpoint (every
        file checked against its manifest's sha256; a run without an id gets one).
    :param schedule: a new run's noise schedule (default: :class:`NoiseSchedule`'s).
    :raises FieldError: a bad option, ``resume`` without a run, no ``denoiser`` for a new run.
    :raises MdError: ``run`` holds another run, files that are no run, or a file of another
        run.
    """
    run = Path(run)
    options = dict(options or {})
    own = _existing_run(run)
    if resume and own is None:
        raise FieldError("resume", True, f"{run} holds no run (no {CONFIG}); start a new one")
    if own is None:
        config = _new_run(run, data, denoiser, preset, options, schedule)
        return RunPlan(config, config)
    _check_same_run(run, own, denoiser, preset, data, resume)
    found = survey(run, own, digests=resume)
    if not resume:
        if found.found is not None:
            raise MdError(
                f"{run} already holds {own.describe()} at step {found.found.step}; resume "
                f"it, or give another run folder"
            )
        config = _new_run(run, data, denoiser, preset, options, schedule)
        return RunPlan(config, config, passed=found.damaged)
    kept = dataclasses.replace(
        own,
        train=_resumed(run, own, options),
        data=data.source(),
        version=mdcore.__version__,
        run_id=own.run_id or new_run_id(),
    )
    step = found.found.step if found.found is not None else 0
    return RunPlan(kept.at_step(step), kept, found.found, found.damaged)
