"""A checkpoint's ``train_state.json``: where training stands, beside the optimiser's tensors
(``train_state.safetensors``). Torch-free."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from mdcore.config import StrictConfig
from mdcore.errors import FieldError

STATE_JSON = "train_state.json"


@dataclasses.dataclass(frozen=True)
class TrainState(StrictConfig):
    """``train_state.json``, read back strictly (a missing or unknown key, a value of the
    wrong type: one line naming the file and the key).

    :ivar step: optimisation steps done.
    :ivar epoch, position: where the batch order stands (:class:`~mdcore.train.data.BatchOrder`).
    :ivar seconds: training seconds of the run so far.
    :ivar ema_updates: updates the EMA has had (its decay warms up over them).
    :ivar param_groups: Adam's hyper-parameters per parameter group, each with ``params``,
        the names of its parameters.
    :ivar run_id: the run's id; empty in runs written before md had ids.
    """

    KIND: ClassVar[str] = "training state"

    step: int
    epoch: int
    position: int
    seconds: float
    ema_updates: int
    param_groups: list[dict[str, Any]]
    run_id: str = ""

    def __post_init__(self) -> None:
        for name in ("step", "epoch", "position", "ema_updates"):
            if getattr(self, name) < 0:
                raise FieldError(name, getattr(self, name), "must be 0 or more")
        for i, group in enumerate(self.param_groups):
            names = group.get("params")
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise FieldError(
                    f"param_groups[{i}].params", names, "must be a list of parameter names"
                )
