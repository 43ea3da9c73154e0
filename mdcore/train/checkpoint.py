"""A training run's checkpoints: weights, EMA weights and optimiser state, no pickles.

    RUN/config.json              what the run is (denoiser + config, grid, schedule, training
                                 config, md version) and the step of the checkpoint
                                 (:mod:`mdcore.train.run_config`)
    RUN/model.safetensors        the network's weights
    RUN/ema.safetensors          their exponential moving average (what sampling uses)
    RUN/train_state.safetensors  the optimiser's tensors, per parameter name
    RUN/train_state.json         step, epoch, position in the epoch, EMA updates, optimiser
                                 hyper-parameters, training seconds

Every file is written to a temp file and renamed. A checkpoint writes all its temp files
before renaming any, so an interrupted write leaves at most a few renames undone; every file
carries its step, and loading refuses a folder whose files disagree.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from mdcore import components
from mdcore.atomic import atomic_write
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError
from mdcore.geometry.tetgrid import TetGrid
from mdcore.train.ema import EMA
from mdcore.train.run_config import CONFIG, RunConfig, read_config
from mdcore.train.strict import first_mismatch

MODEL = "model.safetensors"
EMA_WEIGHTS = "ema.safetensors"
STATE = "train_state.safetensors"
STATE_JSON = "train_state.json"
#: what a complete checkpoint holds besides config.json
CHECKPOINT_FILES = (MODEL, EMA_WEIGHTS, STATE, STATE_JSON)


class CheckpointError(MdError):
    """A run folder that cannot be read or does not fit what it is loaded into."""


def build_model(
    run: str | Path, config: RunConfig, device: torch.device | str = "cpu"
) -> tuple[TetGrid, nn.Module]:
    """The grid and denoiser that ``run``'s config.json names, the network freshly
    initialised (from the global generator) and on ``device``."""
    where = Path(run) / CONFIG
    grid = components.named("grid", config.grid, where=where)(resolution=config.resolution)
    factory = components.named("denoiser", config.denoiser, where=where)
    model = factory(grid, factory.config_class.from_dict(config.model, where))
    return grid, model.to(device)


# saving ------------------------------------------------------------------------------


def _cpu(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {name: t.detach().to("cpu").contiguous() for name, t in tensors.items()}


def _tensor_file(tensors: dict[str, torch.Tensor], step: int) -> Callable[[Path], None]:
    tensors = _cpu(tensors)
    return lambda tmp: save_file(tensors, str(tmp), metadata={"step": str(step)})


def _text_file(text: str) -> Callable[[Path], None]:
    return lambda tmp: tmp.write_text(text, encoding="utf-8")


def _write_together(files: Sequence[tuple[Path, Callable[[Path], None]]]) -> None:
    """Write every file to its temp file first; the renames follow, the first file's last."""
    if not files:
        return
    (path, write), *rest = files

    def write_then_rest(tmp: Path) -> None:
        write(tmp)
        _write_together(rest)

    atomic_write(path, write_then_rest)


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
) -> None:
    """Every file of a checkpoint at ``config.step``.

    :param progress: JSON-safe training position (epoch, position, seconds) for
        train_state.json; the step, EMA update count and optimiser groups are added here.
    """
    run = Path(run)
    step = config.step
    names = [name for name, _ in model.named_parameters()]
    tensors, groups = optimizer_tensors(optimizer, names)
    state = {**progress, "step": step, "ema_updates": ema.num_updates, "param_groups": groups}
    _write_together(
        [
            (run / STATE_JSON, _text_file(json.dumps(state, indent=2, sort_keys=True) + "\n")),
            (run / CONFIG, _text_file(config.to_json())),
            (run / MODEL, _tensor_file(model.state_dict(), step)),
            (run / EMA_WEIGHTS, _tensor_file(ema.weights, step)),
            (run / STATE, _tensor_file(tensors, step)),
        ]
    )


# loading -----------------------------------------------------------------------------


def _require(path: Path) -> Path:
    if not path.is_file():
        raise CheckpointError(
            f"{path} is missing: {path.parent} holds no complete checkpoint (train it, or "
            f"resume its training)"
        )
    return path


def _read_tensors(path: Path, device: torch.device | str) -> tuple[dict[str, torch.Tensor], int]:
    """A checkpoint tensor file's tensors and the step it was written at."""
    try:
        tensors = load_file(str(_require(path)), device=str(device))
        with safe_open(str(path), framework="pt") as f:
            step = int((f.metadata() or {})["step"])
    except (SafetensorError, OSError, KeyError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint file ({exc})") from None
    return tensors, step


def _check_step(path: Path, step: int, expected: int) -> None:
    if step != expected:
        raise CheckpointError(
            f"{path} is from step {step} but {path.parent / CONFIG} says step {expected}: the "
            f"run was interrupted while writing a checkpoint; train a new run in another folder"
        )


def load_weights(
    run: str | Path, model: nn.Module, config: RunConfig, file: str = EMA_WEIGHTS
) -> None:
    """Load ``file`` (``model.safetensors`` or ``ema.safetensors``) strictly into ``model``."""
    path = Path(run) / file
    device = next(model.parameters()).device
    tensors, step = _read_tensors(path, device)
    _check_step(path, step, config.step)
    problem = first_mismatch(model.state_dict(), tensors)
    if problem is not None:
        raise CheckpointError(
            f"{path} does not fit the network of {config.describe()}: {problem} (written by "
            f"another version of the denoiser, or config.json was edited)"
        )
    model.load_state_dict(tensors, strict=True)


def _read_state_json(run: Path, config: RunConfig) -> dict[str, Any]:
    path = _require(run / STATE_JSON)
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: not a training state ({exc})") from None
    _check_step(path, int(state.get("step", -1)), config.step)
    return state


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
    run: str | Path,
    config: RunConfig,
    model: nn.Module,
    ema: EMA,
    optimizer: torch.optim.Optimizer,
) -> dict[str, Any]:
    """Weights, EMA and optimiser of the checkpoint into the given objects; returns the
    contents of train_state.json."""
    run = Path(run)
    state = _read_state_json(run, config)
    load_weights(run, model, config, MODEL)
    weights, step = _read_tensors(run / EMA_WEIGHTS, next(model.parameters()).device)
    _check_step(run / EMA_WEIGHTS, step, config.step)
    problem = first_mismatch(ema.weights, weights)
    if problem is not None:
        raise CheckpointError(
            f"{run / EMA_WEIGHTS} does not fit the network of {config.describe()}: {problem}"
        )
    ema.load_state_dict({"weights": weights, "num_updates": state["ema_updates"]})
    tensors, step = _read_tensors(run / STATE, "cpu")
    _check_step(run / STATE, step, config.step)
    optimizer.load_state_dict(_optimizer_state(tensors, state["param_groups"], model, run / STATE))
    return state


@dataclasses.dataclass(frozen=True, eq=False)
class Checkpoint:
    """A trained network ready to denoise.

    :ivar config: the run's config.json.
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
    """The network ``run``'s config.json names (:func:`build_model`) with its EMA weights,
    or the raw weights with ``ema=False``; strict about files, names and shapes."""
    config = read_config(run)
    if config.step == 0:
        raise CheckpointError(f"{run} has no checkpoint yet (its run stopped before one)")
    grid, model = build_model(run, config, device)
    load_weights(run, model, config, EMA_WEIGHTS if ema else MODEL)
    return Checkpoint(config, grid, model.eval())
