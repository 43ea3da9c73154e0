"""The array-generic helpers under the schedule, the samplers and the loop: draws, generators
and the coefficient tables' one copy per device."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mdcore.diffusion.arrays import _on_device, coefficient, standard_normal
from mdcore.errors import MdError


def test_without_a_generator_draws_come_from_the_global_rngs():
    np.random.seed(4)
    expected = np.random.standard_normal((3, 2)).astype(np.float32)
    np.random.seed(4)
    np.testing.assert_array_equal(standard_normal((3, 2), np.zeros((), np.float32)), expected)

    torch.manual_seed(4)
    expected = torch.randn((3, 2), dtype=torch.float64)
    torch.manual_seed(4)
    drawn = standard_normal((3, 2), torch.zeros((), dtype=torch.float64))
    torch.testing.assert_close(drawn, expected, rtol=0, atol=0)


def test_a_generator_of_the_other_library_is_refused_by_name():
    with pytest.raises(MdError, match=r"torch tensors need a torch.Generator, got Generator;"):
        standard_normal((2,), torch.zeros(()), np.random.default_rng(0))
    with pytest.raises(MdError, match=r"numpy arrays need a numpy.random.Generator, got Gen"):
        standard_normal((2,), np.zeros(()), torch.Generator())


def test_a_table_goes_to_a_device_once():
    first, second = np.linspace(0.1, 0.9, 5), np.linspace(0.2, 0.8, 5)
    for table in (first, second):
        table.setflags(write=False)
    copy = _on_device(first, torch.float32, torch.device("cpu"))
    assert _on_device(second, torch.float32, torch.device("cpu")) is not copy
    assert _on_device(first, torch.float32, torch.device("cpu")) is copy
    assert _on_device(first, torch.float64, torch.device("cpu")) is not copy
    like = torch.zeros((2, 3))
    torch.testing.assert_close(
        coefficient(first, torch.tensor([4, 0]), like),
        torch.tensor([[0.9], [0.1]]),
        rtol=0,
        atol=1e-7,
    )
