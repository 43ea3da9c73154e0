"""Strict comparison of named tensors, so a mismatch is reported by its first key."""

from __future__ import annotations

from collections.abc import Mapping

import torch


def first_mismatch(
    expected: Mapping[str, torch.Tensor], found: Mapping[str, torch.Tensor]
) -> str | None:
    """What differs first between ``expected`` and ``found`` (names and shapes), in the order
    of ``expected``; ``None`` when they match."""
    for name, want in expected.items():
        if name not in found:
            return f"{name} {list(want.shape)} is missing from the file"
        if tuple(found[name].shape) != tuple(want.shape):
            return f"{name} is {list(found[name].shape)} in the file but {list(want.shape)} here"
    extra = [name for name in found if name not in expected]
    if extra:
        return f"the file's {extra[0]} {list(found[extra[0]].shape)} is not wanted here"
    return None
