"""The EMA of the weights: warm-up of the decay, state round trip, strict loading."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from mdcore.errors import MdError
from mdcore.train.ema import EMA


def test_decay_warms_up_then_holds():
    layer = nn.Linear(2, 1, bias=False)
    with torch.no_grad():
        layer.weight.fill_(0.0)
    ema = EMA(layer, decay=0.5)
    expected = 0.0
    for u, value in enumerate([1.0, 2.0, 4.0, 8.0]):
        decay = min(0.5, (1 + u) / (10 + u))
        assert ema.current_decay() == pytest.approx(decay)
        with torch.no_grad():
            layer.weight.fill_(value)
        ema.update(layer)
        expected = decay * expected + (1 - decay) * value
        assert ema.weights["weight"][0, 0].item() == pytest.approx(expected)
    assert ema.num_updates == 4
    assert EMA(layer).current_decay() == pytest.approx(0.1)  # 1/10 at the first update


def test_state_round_trips():
    source = nn.Linear(3, 2)
    ema = EMA(source)
    with torch.no_grad():
        source.weight.add_(1.0)
    ema.update(source)
    restored = EMA(nn.Linear(3, 2))
    restored.load_state_dict(ema.state_dict())
    assert restored.num_updates == 1
    assert restored.weights.keys() == ema.weights.keys()
    for name, value in ema.weights.items():
        assert torch.equal(restored.weights[name], value), name
    assert not torch.equal(restored.weights["weight"], source.weight)


class Counted(nn.Linear):
    """A layer with an integer buffer, which is not averaged."""

    def __init__(self) -> None:
        super().__init__(3, 1)
        self.register_buffer("seen", torch.zeros((), dtype=torch.int64))


def test_integer_state_is_not_averaged():
    source = Counted()
    with torch.no_grad():
        source.bias.fill_(0.0)
    ema = EMA(source)
    assert set(ema.weights) == {"weight", "bias"}
    with torch.no_grad():
        source.bias.fill_(2.0)
        source.seen.fill_(7)
    ema.update(source)
    assert ema.weights["bias"].item() == pytest.approx(0.9 * 2.0)  # decay 1/10 at the first
    assert set(ema.state_dict()["weights"]) == {"weight", "bias"}


@pytest.mark.parametrize("decay", [-0.1, 1.0, 1.5])
def test_a_decay_outside_zero_to_one_is_refused(decay):
    with pytest.raises(MdError, match=rf"EMA decay must be in \[0, 1\), got {decay}"):
        EMA(nn.Linear(2, 1), decay=decay)


def test_decay_zero_follows_the_weights():
    layer = nn.Linear(2, 1)
    ema = EMA(layer, decay=0.0)
    with torch.no_grad():
        layer.weight.fill_(3.0)
    ema.update(layer)
    assert torch.equal(ema.weights["weight"], layer.weight)


def test_loading_another_shape_names_the_tensor():
    ema = EMA(nn.Linear(3, 2))
    with pytest.raises(MdError, match=r"weight is \[2, 4\] in the file but \[2, 3\] here"):
        ema.load_state_dict(EMA(nn.Linear(4, 2)).state_dict())
