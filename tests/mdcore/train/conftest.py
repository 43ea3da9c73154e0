"""Fixtures of the training tests."""

from __future__ import annotations

import pytest

from tests.mdcore.train.helpers import one_torch_thread


@pytest.fixture(autouse=True, scope="package")
def _one_torch_thread():
    with one_torch_thread():
        yield
