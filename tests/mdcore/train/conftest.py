"""Fixtures of the training tests."""

from __future__ import annotations

import pytest

from mdcore.torch_threads import one_torch_thread
from mdcore.train.data import GridDataset
from tests.mdcore.train.helpers import write_dataset


@pytest.fixture(autouse=True, scope="package")
def _one_torch_thread():
    with one_torch_thread():
        yield


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Four records of the bcc grid at R=8."""
    return GridDataset.load(write_dataset(tmp_path_factory.mktemp("data")))
