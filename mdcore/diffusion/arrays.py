"""Array-generic helpers, so that one copy of the diffusion arithmetic serves numpy and torch.

Torch is never imported here. An array is a torch tensor when its type comes from the torch
package, and then torch is already in ``sys.modules``; everything else is treated as numpy.
That keeps these modules usable by the torch-free onnxruntime sampler.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from mdcore.errors import MdError

#: a numpy.ndarray or a torch.Tensor
Array = Any


def is_torch(x: object) -> bool:
    """Whether ``x`` (an array or a generator) comes from torch."""
    return type(x).__module__.split(".", 1)[0] == "torch"


def _torch() -> Any:
    # Only reached with a torch object in hand, so torch has been imported by its owner.
    return sys.modules["torch"]


def _check_labels(labels: np.ndarray, num_timesteps: int) -> None:
    if labels.dtype.kind not in "iu":
        raise MdError(f"timesteps must be integer labels, got dtype {labels.dtype}")
    if labels.size and (labels.min() < 0 or labels.max() >= num_timesteps):
        raise MdError(
            f"timesteps must be labels in [0, {num_timesteps}), got values from "
            f"{labels.min()} to {labels.max()}"
        )


def coefficient(table: np.ndarray, t: Any, like: Array) -> float | Array:
    """``table[t]`` ready to multiply ``like`` [B, ...].

    An int ``t`` gives a Python float, which keeps ``like``'s dtype in the product. Labels
    ``t`` [B] give an array of ``like``'s kind, dtype and device, shaped [B, 1, ...] so that it
    broadcasts over ``like``. Torch labels are not range-checked: that would cost a device sync.
    """
    if isinstance(t, int | np.integer):
        _check_labels(np.asarray(t), len(table))
        return float(table[t])
    shape = (-1,) + (1,) * (like.ndim - 1)
    if is_torch(like):
        torch = _torch()
        values = _on_device(table, like.dtype, like.device)
        return values[torch.as_tensor(t, device=like.device)].reshape(shape)
    labels = np.asarray(t)
    _check_labels(labels, len(table))
    return table[labels].astype(like.dtype, copy=False).reshape(shape)


#: (id(table), dtype, device) -> (table, its torch copy); the table is kept so its id stays
#: its own. A copy per call would be a blocking host-to-device transfer on every step.
_device_tables: dict[tuple, tuple[np.ndarray, Any]] = {}


def _on_device(table: np.ndarray, dtype: Any, device: Any) -> Any:
    key = (id(table), dtype, device)
    found = _device_tables.get(key)
    if found is None or found[0] is not table:
        # cast on the host: tables are read-only, and some devices (MPS) lack float64
        found = (table, _torch().tensor(table, dtype=dtype).to(device))
        _device_tables[key] = found
    return found[1]


class SampleStreams:
    """One numpy random stream per sample of a batch [B, ...]: row i of every draw comes from
    stream i. What a sample draws then depends on its own stream alone, not on the batch it
    runs in, nor on whether numpy or torch (on any device) holds the batch.

    :param streams: B generators, one per row.
    """

    def __init__(self, streams: Sequence[np.random.Generator]) -> None:
        self.streams = list(streams)

    def __len__(self) -> int:
        return len(self.streams)

    def standard_normal(self, shape: tuple[int, ...], like: Array) -> Array:
        """A draw of ``shape`` ([B, ...]) with ``like``'s kind, dtype and device."""
        if not shape or shape[0] != len(self.streams):
            raise MdError(
                f"a draw of shape {list(shape)} for {len(self.streams)} sample streams: the "
                "first dimension must be the batch, one row per stream"
            )
        rows = np.stack([stream.standard_normal(shape[1:]) for stream in self.streams])
        return as_values(rows, like)


def standard_normal(shape: Sequence[int], like: Array, generator: Any = None) -> Array:
    """A standard-normal draw of ``shape`` with ``like``'s kind, dtype and device.

    :param generator: :class:`SampleStreams` (one numpy stream per row, for numpy and torch
        alike), a ``numpy.random.Generator`` for numpy, a ``torch.Generator`` (on ``like``'s
        device) for torch; None draws from the library's global RNG. Numpy draws are made in
        float64 and then cast, so a seed gives the same numbers for any dtype.
    """
    shape = tuple(int(n) for n in shape)
    if isinstance(generator, SampleStreams):
        return generator.standard_normal(shape, like)
    if is_torch(like):
        if generator is not None and not is_torch(generator):
            raise MdError(
                f"torch tensors need a torch.Generator, got {type(generator).__name__}; "
                "pass torch.Generator(device).manual_seed(seed) or None"
            )
        return _torch().randn(shape, generator=generator, dtype=like.dtype, device=like.device)
    source = np.random if generator is None else generator
    if not hasattr(source, "standard_normal"):
        raise MdError(
            f"numpy arrays need a numpy.random.Generator, got {type(generator).__name__}; "
            "pass numpy.random.default_rng(seed) or None"
        )
    return np.asarray(source.standard_normal(shape)).astype(like.dtype, copy=False)


def as_values(a: Array, like: Array) -> Array:
    """``a`` as an array of ``like``'s kind, dtype and device."""
    if is_torch(like):
        return _torch().as_tensor(a, dtype=like.dtype, device=like.device)
    return np.asarray(a, dtype=like.dtype)


def as_mask(a: Array, like: Array) -> Array:
    """``a`` as a boolean array of ``like``'s kind and device."""
    if is_torch(like):
        torch = _torch()
        return torch.as_tensor(a, dtype=torch.bool, device=like.device)
    return np.asarray(a, dtype=bool)


def where(mask: Array, a: Array, b: Array | float) -> Array:
    """``a`` where ``mask`` holds, else ``b``; ``a`` decides the array kind."""
    if is_torch(a):
        return _torch().where(mask, a, b)
    return np.where(mask, a, b)


def concatenate(parts: Sequence[Array]) -> Array:
    """``parts`` joined along the first dimension (the batch), numpy or torch as they are."""
    if is_torch(parts[0]):
        return _torch().cat(list(parts))
    return np.concatenate(parts)


def full_labels(t: int, batch: int, like: Array) -> Array:
    """Label ``t`` (a timestep, or a family) for every sample: int64 [B], numpy or torch (on
    ``like``'s device)."""
    if is_torch(like):
        torch = _torch()
        return torch.full((batch,), t, dtype=torch.long, device=like.device)
    return np.full(batch, t, dtype=np.int64)
