"""A training run's checkpoints: weights, EMA weights and optimiser state, no pickles.

A checkpoint is one folder, ``RUN/checkpoints/step-00000020/`` (the layout is in
:mod:`mdcore.train.run_folder`), written as a unit (:mod:`mdcore.train.commit`). Every file
of it carries the run's id and the step: the safetensors files in their metadata, the JSON
files as keys, so loading refuses a file of another run or of another step, naming it.
"""

from __future__ import annotations

import dataclasses
import errno
import inspect
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from mdcore import components
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError, one_line
from mdcore.geometry.tetgrid import TetGrid
from mdcore.train.commit import FileWriter, commit_folder
from mdcore.train.ema import EMA
from mdcore.train.manifest import MANIFEST
from mdcore.train.run_config import CONFIG, RunConfig
from mdcore.train.run_folder import (
    EMA_WEIGHTS,
    MODEL,
    STATE,
    CheckpointError,
    checkpoint_folder,
    folder_of,
    foreign_file,
    prune,
    read_config,
)
from mdcore.train.strict import first_mismatch
from mdcore.train.train_state import STATE_JSON, TrainState


def build_model(
    where: str | Path, config: RunConfig, device: torch.device | str = "cpu"
) -> tuple[TetGrid, nn.Module]:
    """The grid and denoiser that the config.json in the folder ``where`` names, the
    network freshly initialised (from the global generator) and on ``device``."""
    where = Path(where) / CONFIG
    grid = components.named("grid", config.grid, where=where)(resolution=config.resolution)
    factory = components.named("denoiser", config.denoiser, where=where)
    model_config = factory.config_class.from_dict(config.model, where)
    if model_config.num_classes != len(config.families):
        raise MdError(
            f"{where} names {len(config.families)} families but its model config has "
            f"num_classes {model_config.num_classes}; the file was edited or is damaged"
        )
    model = factory(grid, model_config)
    if config.families and "label" not in inspect.signature(model.forward).parameters:
        raise MdError(
            f"denoiser {config.denoiser} takes no label (its forward has no label argument), "
            "so it cannot train on several dataset folders; train it on one folder"
        )
    return grid, model.to(device)


# saving ------------------------------------------------------------------------------


def _tensor_file(tensors: dict[str, torch.Tensor], config: RunConfig) -> FileWriter:
    """Writes ``tensors`` (copied to the CPU when the file is written) with the run's id and
    the step in the metadata."""
    metadata = {"step": str(config.step), "run_id": config.run_id}

    def write(path: Path) -> None:
        cpu = {name: t.detach().to("cpu").contiguous() for name, t in tensors.items()}
        try:
            save_file(cpu, str(path), metadata=metadata)
        except SafetensorError as exc:  # its I/O errors are text: "... (os error 28)"
            code = re.search(r"\(os error (\d+)\)", str(exc))
            raise OSError(int(code[1]) if code else errno.EIO, one_line(exc)) from None

    return write


def optimizer_tensors(optimizer: torch.optim.Optimizer, names: Sequence[str]):
    """The optimiser's state as named tensors ``state/<param>/<key>`` and its param groups
    as JSON-safe dicts with parameter names instead of indices."""
    state = optimizer.state_dict()
    tensors = {
        f"state/{names[index]}/{key}": value
        for index, entries in state["state"].items()
        for key, value in entries.items()
    }
    groups = [
        {**group, "params": [names[i] for i in group["params"]]} for group in state["param_groups"]
    ]
    return tensors, groups


def save_checkpoint(
    run: str | Path,
    config: RunConfig,
    model: nn.Module,
    ema: EMA,
    optimizer: torch.optim.Optimizer,
    progress: dict[str, Any],
    keep: int,
) -> Path:
    """Commit the checkpoint of ``config.step`` to ``RUN/checkpoints/step-N/``, then remove
    all but the newest ``keep`` checkpoints.

    :param progress: ``epoch``, ``position`` and ``seconds`` for train_state.json.
    :returns: the checkpoint's folder.
    :raises WriteError: it could not be written (nothing of it is left; the older
        checkpoints are as they were).
    """
    names = [name for name, _ in model.named_parameters()]
    tensors, groups = optimizer_tensors(optimizer, names)
    state = TrainState(
        **progress,
        step=config.step,
        ema_updates=ema.num_updates,
        param_groups=groups,
        run_id=config.run_id,
    )
    folder = commit_folder(
        checkpoint_folder(run, config.step),
        config.run_id,
        config.step,
        [
            (CONFIG, config.file_text().encode()),
            (STATE_JSON, state.to_json().encode()),
            (MODEL, _tensor_file(model.state_dict(), config)),
            (EMA_WEIGHTS, _tensor_file(ema.weights, config)),
            (STATE, _tensor_file(tensors, config)),
        ],
    )
    prune(run, keep)
    return folder


# loading -----------------------------------------------------------------------------


def _require(path: Path) -> Path:
    if not path.is_file():
        raise CheckpointError(
            f"{path} is missing: {path.parent} holds no complete checkpoint (train it, or "
            f"resume its training)"
        )
    return path


def _check_origin(path: Path, metadata: dict[str, Any], config: RunConfig) -> None:
    """``path``'s run id and step (from its metadata or JSON) are its checkpoint's.

    A file without an id is a file of the flat layout, from before md had ids: accepted
    only there (a folder without a manifest)."""
    theirs = metadata.get("run_id", "")
    legacy = theirs == "" and not (path.parent / MANIFEST).is_file()
    if theirs != config.run_id and not legacy:
        raise foreign_file(path, theirs, config.run_id)
    if str(metadata.get("step")) != str(config.step):
        raise CheckpointError(
            f"{path} is from step {metadata.get('step')} but {path.parent / CONFIG} says step "
            f"{config.step}: the folder mixes the files of two checkpoints; resume or load "
            f"another checkpoint"
        )


def _read_tensors(
    path: Path, device: torch.device | str, config: RunConfig
) -> dict[str, torch.Tensor]:
    """A checkpoint tensor file's tensors, checked to be of ``config``'s run and step."""
    try:
        tensors = load_file(str(_require(path)), device=str(device))
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint file ({exc})") from None
    _check_origin(path, metadata, config)
    return tensors


def load_weights(
    folder: str | Path, model: nn.Module, config: RunConfig, file: str = EMA_WEIGHTS
) -> None:
    """Load ``file`` (``model.safetensors`` or ``ema.safetensors``) of the checkpoint folder
    ``folder``, whose config.json is ``config``, strictly into ``model``."""
    path = Path(folder) / file
    tensors = _read_tensors(path, next(model.parameters()).device, config)
    problem = first_mismatch(model.state_dict(), tensors)
    if problem is not None:
        raise CheckpointError(
            f"{path} does not fit the network of {config.describe()}: {problem} (written by "
            f"another version of the denoiser, or config.json was edited)"
        )
    model.load_state_dict(tensors, strict=True)


def _optimizer_state(
    tensors: dict[str, torch.Tensor], groups: list[dict[str, Any]], model: nn.Module, where: Path
) -> dict[str, Any]:
    """``optimizer.state_dict()`` rebuilt from named tensors, strictly against ``model``."""
    params = dict(model.named_parameters())
    index = {name: i for i, name in enumerate(params)}
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        parts = key.split("/")
        if len(parts) != 3 or parts[0] != "state":
            raise CheckpointError(f"{where} holds {key}, which is no optimiser state")
        _, name, entry = parts
        if name not in params:
            raise CheckpointError(f"{where} holds state for {name}, which the model lacks")
        if value.dim() > 0 and value.shape != params[name].shape:
            raise CheckpointError(
                f"{where} does not match the model: {key} is {list(value.shape)} but "
                f"{name} is {list(params[name].shape)}"
            )
        if value.dim() > 0:  # laid out as its parameter (channels-last ones too): fused Adam
            # steps weight and state as flat memory side by side, so mismatched strides would
            # pair each weight with another entry's moments
            value = torch.empty_like(params[name], dtype=value.dtype, device="cpu").copy_(value)
        state.setdefault(index[name], {})[entry] = value
    try:
        param_groups = [{**g, "params": [index[name] for name in g["params"]]} for g in groups]
    except KeyError as exc:
        raise CheckpointError(f"{where} names parameter {exc}, which the model lacks") from None
    return {"state": state, "param_groups": param_groups}


def load_train_state(
    folder: str | Path,
    config: RunConfig,
    model: nn.Module,
    ema: EMA,
    optimizer: torch.optim.Optimizer,
) -> TrainState:
    """Weights, EMA and optimiser of the checkpoint in ``folder`` (whose config.json is
    ``config``) into the given objects; returns its train_state.json."""
    folder = Path(folder)
    path = _require(folder / STATE_JSON)
    state = TrainState.load(path)
    _check_origin(path, {"run_id": state.run_id, "step": state.step}, config)
    load_weights(folder, model, config, MODEL)
    weights = _read_tensors(folder / EMA_WEIGHTS, next(model.parameters()).device, config)
    problem = first_mismatch(ema.weights, weights)
    if problem is not None:
        raise CheckpointError(
            f"{folder / EMA_WEIGHTS} does not fit the network of {config.describe()}: {problem}"
        )
    ema.load_state_dict({"weights": weights, "num_updates": state.ema_updates})
    tensors = _read_tensors(folder / STATE, "cpu", config)
    rebuilt = _optimizer_state(tensors, state.param_groups, model, folder / STATE)
    try:
        optimizer.load_state_dict(rebuilt)
    except ValueError as exc:  # groups of other sizes than the model's
        raise CheckpointError(f"{path} does not fit the optimiser: {exc}") from None
    return state


@dataclasses.dataclass(frozen=True, eq=False)
class Checkpoint:
    """A trained network ready to denoise.

    :ivar config: the config.json of the checkpoint loaded (``step``: its step).
    :ivar grid: the grid it denoises.
    :ivar model: the network in eval mode, with the weights asked for.
    """

    config: RunConfig
    grid: TetGrid
    model: nn.Module

    @property
    def schedule(self) -> NoiseSchedule:
        return self.config.noise_schedule()


def load_checkpoint(
    run: str | Path, device: torch.device | str = "cpu", *, ema: bool = True
) -> Checkpoint:
    """The network of ``run``'s newest whole checkpoint (:func:`read_config`) with its EMA
    weights, or the raw weights with ``ema=False``; strict about files, names and shapes.
    ``run`` may be a checkpoint folder (``RUN/checkpoints/step-00000020``) too."""
    config = read_config(run)
    if config.step == 0:
        raise CheckpointError(f"{run} has no checkpoint yet (its run stopped before one)")
    folder = folder_of(run, config.step)
    grid, model = build_model(folder, config, device)
    load_weights(folder, model, config, EMA_WEIGHTS if ema else MODEL)
    return Checkpoint(config, grid, model.eval())
