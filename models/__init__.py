"""The pretrained model that ships with md (docs/model-card.md): what ``md sample`` and
``md export`` use when no run is given, and what ``md demo`` samples.

One folder, both paths: ``config.json`` + ``ema.safetensors`` are a run folder that md sample
reads; ``model.onnx`` + ``model.json`` are its export for the torch-free runtime.
models/recipe.sh is how it was made.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from mdcore.errors import MdError

#: the bundled model's folder in this package
NAME = "chair-r24"
#: what md sample needs of a run folder (EMA weights only: the raw ones are not shipped)
RUN_FILES = ("config.json", "ema.safetensors")
#: what the ONNX runtime needs
ONNX_FILES = ("model.onnx", "model.json")


def _folder(needed: tuple[str, ...]) -> Path:
    folder = Path(str(files(__name__) / NAME))
    missing = [name for name in needed if not (folder / name).is_file()]
    if missing:
        raise MdError(
            f"the bundled model lacks {', '.join(missing)} in {folder}; reinstall md "
            "(pip install --force-reinstall .) or give a trained RUN"
        )
    return folder


def bundled_run() -> Path:
    """The bundled model's run folder (``config.json`` and EMA weights)."""
    return _folder(RUN_FILES)


def bundled_onnx() -> Path:
    """The bundled model's ``model.onnx`` (``model.json`` beside it)."""
    return _folder(ONNX_FILES) / "model.onnx"
