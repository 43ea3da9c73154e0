"""An exponential moving average of a network's weights, the ones sampling uses."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from mdcore.errors import MdError
from mdcore.train.config import DEFAULT_DECAY
from mdcore.train.strict import first_mismatch


class EMA:
    """Averages of every floating-point entry of ``model.state_dict()``.

    Update ``u`` (0-based) uses ``decay_u = min(decay, (1 + u) / (10 + u))``: early averages
    follow the weights closely, so a young run's EMA is not stuck near the random init.

    :param model: the network whose weights are averaged; the averages start as a copy.
    :param decay: the long-run decay.
    """

    def __init__(self, model: nn.Module, decay: float = DEFAULT_DECAY) -> None:
        if not 0.0 <= decay < 1.0:
            raise MdError(f"EMA decay must be in [0, 1), got {decay}")
        self.decay = decay
        self.num_updates = 0
        self.weights: dict[str, torch.Tensor] = {
            name: value.detach().clone() for name, value in _averaged(model).items()
        }

    def current_decay(self) -> float:
        """The decay the next update uses."""
        u = self.num_updates
        return min(self.decay, (1 + u) / (10 + u))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Move every average towards ``model``'s current weights."""
        weight = 1.0 - self.current_decay()
        current = _averaged(model)
        names = list(self.weights)
        torch._foreach_lerp_([self.weights[n] for n in names], [current[n] for n in names], weight)
        self.num_updates += 1

    def state_dict(self) -> dict[str, Any]:
        """``{"num_updates": int, "weights": {name: tensor}}``."""
        return {"num_updates": self.num_updates, "weights": dict(self.weights)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Strict: the same names and shapes as the averages; the first mismatch is named."""
        weights = state["weights"]
        problem = first_mismatch(self.weights, weights)
        if problem is not None:
            raise MdError(f"EMA state does not match the model: {problem}")
        for name, mine in self.weights.items():
            mine.copy_(weights[name])
        self.num_updates = int(state["num_updates"])


def _averaged(model: nn.Module) -> dict[str, torch.Tensor]:
    return {
        name: value for name, value in model.state_dict().items() if torch.is_floating_point(value)
    }
