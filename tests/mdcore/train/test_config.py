"""The training options: strict keys and types, and a value out of range named by its field."""

from __future__ import annotations

import pytest

from mdcore.config import ConfigError
from mdcore.errors import FieldError
from mdcore.train.config import TrainConfig


def test_it_round_trips_and_integers_become_floats():
    config = TrainConfig(steps=5, lr=1e-3, precision="bf16")
    assert TrainConfig.from_dict(config.to_dict()) == config
    assert TrainConfig.from_dict({"lr": 1}).lr == 1.0


@pytest.mark.parametrize(
    ("values", "line"),
    [
        ({"batch": 0}, "batch=0: must be at least 1"),
        ({"warmup": -1}, "warmup=-1: must be at least 0"),
        ({"checkpoint_every": 0}, "checkpoint_every=0: must be at least 1"),
        ({"keep": 0}, "keep=0: must be at least 1"),
        ({"seed": -2}, "seed=-2: must be 0 or more"),
        ({"lr": 0.0}, "lr=0.0: must be positive"),
        ({"grad_clip": -1.0}, "grad_clip=-1.0: must be positive"),
        ({"shift": -0.1}, "shift=-0.1: must be 0 or more"),
        ({"ema_decay": 1.0}, "ema_decay=1.0: must be in [0, 1)"),
        ({"precision": "fp16"}, "precision='fp16': use one of fp32, bf16"),
    ],
)
def test_a_value_out_of_range_is_a_field_error(values, line):
    with pytest.raises(FieldError) as error:
        TrainConfig.from_dict(values)
    assert str(error.value) == line
    assert error.value.field == next(iter(values))


def test_unknown_keys_and_wrong_types_are_refused_naming_the_key():
    with pytest.raises(ConfigError, match=r"^unknown training config key\(s\) batchsize; known: "):
        TrainConfig.from_dict({"batchsize": 4})
    with pytest.raises(ConfigError, match=r'^steps is "many", expected an integer$'):
        TrainConfig.from_dict({"steps": "many"})


def test_read_from_a_file_a_value_out_of_range_names_the_file():
    with pytest.raises(ConfigError, match=r"^run/config.json: batch=0: must be at least 1$"):
        TrainConfig.from_dict({"batch": 0}, "run/config.json")
