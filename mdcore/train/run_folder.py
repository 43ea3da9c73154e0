"""A training run's folder: its checkpoints, the newest whole one, and what killed writers
left behind. Torch-free.

    RUN/config.json                  the run: identity and options (:mod:`.run_config`)
    RUN/checkpoints/step-00000020/   one checkpoint, written as a unit (:mod:`.commit`):
        config.json                  the run's config as the checkpoint was written, its step
        model.safetensors            the network's weights
        ema.safetensors              their moving average (what sampling loads)
        train_state.safetensors      the optimiser's tensors
        train_state.json             where training stands (:mod:`.train_state`)
        manifest.json                run id, step, size and sha256 of each file above
    RUN/metrics.csv, RUN/loss.png    the logs (:mod:`.logs`)
    RUN/.md-writer.lock              md train's writer lock (:mod:`mdcore.folder_lock`)

Runs written before ``checkpoints/`` (the flat layout) hold their one checkpoint at the top:
``RUN/config.json`` with its step and the tensor files beside it. They load and resume as
they are; a resumed one writes its next checkpoints into ``checkpoints/``. A checkpoint
folder given as RUN is a flat run of its one checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import struct
import warnings
from pathlib import Path

from mdcore.atomic import TEMP_PATTERN, write_error
from mdcore.config import ConfigError
from mdcore.errors import MdError
from mdcore.folder_lock import LOCK_NAME
from mdcore.train.commit import remove_folder
from mdcore.train.manifest import MANIFEST, CheckpointManifest
from mdcore.train.run_config import CONFIG, RunConfig, read_run_config
from mdcore.train.train_state import STATE_JSON

CHECKPOINTS = "checkpoints"
MODEL = "model.safetensors"
EMA_WEIGHTS = "ema.safetensors"
STATE = "train_state.safetensors"
#: what a checkpoint folder holds besides its manifest
CHECKPOINT_FILES = (CONFIG, STATE_JSON, MODEL, EMA_WEIGHTS, STATE)

_STEP_FOLDER = re.compile(r"step-(\d{8,})")


class CheckpointError(MdError):
    """A run folder that cannot be read or does not fit what it is loaded into."""


def checkpoint_folder(run: str | Path, step: int) -> Path:
    """``RUN/checkpoints/step-00000020``: where the checkpoint of ``step`` is written."""
    return Path(run) / CHECKPOINTS / f"step-{step:08d}"


def folder_of(run: str | Path, step: int) -> Path:
    """The folder holding ``run``'s checkpoint of ``step``: its ``checkpoints/`` folder, or
    the run folder itself (the flat layout)."""
    folder = checkpoint_folder(run, step)
    return folder if folder.is_dir() else Path(run)


def _run_name(run_id: str) -> str:
    return f"run {run_id}" if run_id else "a run without an id"


def foreign_file(path: Path, theirs: str, ours: str) -> CheckpointError:
    """The error for a file that carries another run's id than the run it is in."""
    return CheckpointError(
        f"{path} belongs to {_run_name(theirs)} but the run is {_run_name(ours)}: it was copied "
        f"in from another run; put the run's own file back, or remove {path.parent}"
    )


def _file_run_id(path: Path) -> str | None:
    """The run id a checkpoint file carries (a JSON file's ``run_id``, a safetensors file's
    metadata), ``""`` for none; ``None`` if the file cannot be read as either."""
    try:
        if path.suffix == ".safetensors":
            with open(path, "rb") as f:
                (length,) = struct.unpack("<Q", f.read(8))
                header = json.loads(f.read(min(length, 1 << 24)))
            values = header.get("__metadata__") or {}
        else:
            values = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, struct.error):
        return None
    run_id = values.get("run_id", "") if isinstance(values, dict) else None
    return run_id if isinstance(run_id, str) else None


@dataclasses.dataclass(frozen=True)
class Found:
    """A whole checkpoint. :ivar folder: where its files are. :ivar config: its config.json
    (``step``: the checkpoint's)."""

    folder: Path
    config: RunConfig

    @property
    def step(self) -> int:
        return self.config.step


@dataclasses.dataclass(frozen=True)
class Damaged:
    """A checkpoint folder that is not whole, and why."""

    folder: Path
    why: str

    def __str__(self) -> str:
        return f"{self.folder} is damaged ({self.why})"


@dataclasses.dataclass(frozen=True)
class Survey:
    """:ivar found: the newest whole checkpoint (``None``: none). :ivar damaged: the newer
    ones passed over, newest first."""

    found: Found | None
    damaged: tuple[Damaged, ...] = ()


def _inspect(folder: Path, step: int, run_id: str, digests: bool) -> str | None:
    """Why the checkpoint folder of ``step`` is not whole, or ``None`` when it is.

    :raises CheckpointError: a file of it carries another run's id.
    """
    path = folder / MANIFEST
    if not path.is_file():
        return f"it has no {MANIFEST}"
    try:
        manifest = CheckpointManifest.load(path)
    except ConfigError as exc:
        return str(exc)
    if manifest.run_id != run_id:
        raise foreign_file(path, manifest.run_id, run_id)
    if manifest.step != step:
        return f"its {MANIFEST} says step {manifest.step}"
    if set(manifest.files) != set(CHECKPOINT_FILES):
        return f"its {MANIFEST} lists {', '.join(sorted(manifest.files))}"
    mismatch = manifest.mismatch(folder, digests=digests)
    if mismatch is None:
        return None
    name, why = mismatch
    theirs = _file_run_id(folder / name)
    if theirs is not None and theirs != run_id:
        raise foreign_file(folder / name, theirs, run_id)
    return why


def _load_found(folder: Path, step: int, run_id: str) -> Found:
    config = RunConfig.load(folder / CONFIG)
    if config.run_id != run_id:
        raise foreign_file(folder / CONFIG, config.run_id, run_id)
    if config.step != step:
        raise CheckpointError(
            f"{folder / CONFIG} says step {config.step} but its checkpoint is of step {step}; "
            f"remove {folder}"
        )
    return Found(folder, config)


def step_folders(run: Path) -> list[tuple[int, Path]]:
    """``(step, folder)`` of every ``checkpoints/step-N`` folder of ``run``, newest first."""
    try:
        entries = list((run / CHECKPOINTS).iterdir())
    except OSError:
        return []
    found = [(int(m[1]), p) for p in entries if (m := _STEP_FOLDER.fullmatch(p.name))]
    return sorted(found, reverse=True)


def survey(run: str | Path, own: RunConfig, *, digests: bool) -> Survey:
    """The newest whole checkpoint of ``run``, whose config.json is ``own``, and the newer
    ones that are not whole.

    A ``checkpoints/`` folder is whole when it has its final name, a manifest that parses,
    of the run's id and of its step, and every file of it with the manifest's size (and,
    with ``digests``, its sha256). The flat layout's checkpoint (``own.step`` > 0) comes
    after the ``checkpoints/`` ones of later steps.

    :raises CheckpointError: a file carries another run's id.
    :raises mdcore.config.ConfigError: the config.json of a whole checkpoint does not fit.
    """
    run = Path(run)
    candidates = [(step, 1, folder) for step, folder in step_folders(run)]
    if own.step > 0:
        candidates.append((own.step, 0, run))
    damaged = []
    for step, _, folder in sorted(candidates, reverse=True):
        if folder == run and not (run / MANIFEST).is_file():
            return Survey(Found(run, own), tuple(damaged))  # the flat layout: no manifest
        why = _inspect(folder, step, own.run_id, digests)
        if why is None:
            return Survey(_load_found(folder, step, own.run_id), tuple(damaged))
        damaged.append(Damaged(folder, why))
    return Survey(None, tuple(damaged))


def read_config(run: str | Path) -> RunConfig:
    """The config of ``run``'s newest whole checkpoint (what loading it loads: its ``step``
    is the checkpoint's), or ``RUN/config.json``'s (step 0) when it has none. Newer
    checkpoint folders that are not whole are passed over with a warning each.

    :raises MdError: ``run`` is no run folder.
    :raises CheckpointError: the checkpoint holds a file of another run.
    """
    own = read_run_config(run)
    found = survey(run, own, digests=False)
    for damaged in found.damaged:
        warnings.warn(f"{damaged}; loading an older checkpoint", stacklevel=2)
    return found.found.config if found.found is not None else own


def is_leftover(name: str) -> bool:
    """A name md train's own bookkeeping leaves in a folder that holds no run yet: its
    writer lock, a temp file of a killed write."""
    return name == LOCK_NAME or TEMP_PATTERN.fullmatch(name) is not None


def clean(run: str | Path, remove: tuple[Path, ...] = ()) -> None:
    """Remove what killed writers left in ``run`` (temp files and folders, in it and in its
    ``checkpoints/``) and the checkpoint folders ``remove``.

    Every temp file goes, however young: the caller holds the run's writer lock, so no live
    writer owns one.

    :raises WriteError: one cannot be removed.
    """
    run = Path(run)
    for folder in (run, run / CHECKPOINTS):
        if not folder.is_dir():
            continue
        for path in folder.iterdir():
            if TEMP_PATTERN.fullmatch(path.name) is None:
                continue
            try:
                if path.is_dir() and not path.is_symlink():
                    shutil.rmtree(path)
                else:
                    path.unlink(missing_ok=True)
            except OSError as exc:
                raise write_error(path, exc) from None
    for folder in remove:
        if folder.is_dir():
            remove_folder(folder)


def prune(run: str | Path, keep: int) -> None:
    """Remove all but the newest ``keep`` checkpoint folders of ``run``'s ``checkpoints/``
    (the flat layout's files stay: they are the run's history from before)."""
    for _, folder in step_folders(Path(run))[keep:]:
        remove_folder(folder)
