"""--device: names md cannot compute on are one line with the fix."""

from __future__ import annotations

import pytest
import torch

from md_cli.devices import pick_device
from mdcore.errors import MdError


def test_cpu_and_auto_resolve():
    assert pick_device("cpu") == torch.device("cpu")
    assert pick_device("auto").type in ("cpu", "cuda")


@pytest.mark.parametrize(
    ("name", "error"),
    [
        ("meta", "--device meta: md runs on cpu or cuda; use auto, cpu, cuda or cuda:N"),
        ("xla", "--device xla: md runs on cpu or cuda"),
        ("gpu", "--device 'gpu' is not a device"),
    ],
)
def test_devices_md_cannot_use_are_refused(name, error):
    with pytest.raises(MdError, match=error.replace("(", r"\(").replace(")", r"\)")):
        pick_device(name)


def test_a_cuda_index_beyond_the_machine_is_refused():
    with pytest.raises(MdError, match="cuda:99"):
        pick_device("cuda:99")
