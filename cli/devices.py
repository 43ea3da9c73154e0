"""Resolving ``--device``: ``auto`` and names to a torch device, with one-line errors."""

from __future__ import annotations

import torch

from mdcore.errors import MdError


def pick_device(name: str) -> torch.device:
    """``auto`` is the local CUDA device under torchrun, else cuda if present, else cpu."""
    if name == "auto":
        if not torch.cuda.is_available():
            return torch.device("cpu")
        import os

        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    try:
        device = torch.device(name)
    except RuntimeError:
        raise MdError(f"--device {name!r} is not a device; use auto, cpu, cuda or cuda:N") from None
    if device.type not in ("cpu", "cuda"):  # meta, xla, ...: md's kernels need real memory
        raise MdError(f"--device {name}: md runs on cpu or cuda; use auto, cpu, cuda or cuda:N")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise MdError(f"--device {name}: this torch build sees no CUDA device; use --device cpu")
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        count = torch.cuda.device_count()
        raise MdError(
            f"--device {name}: this machine has {count} CUDA device(s); use cuda:0 to "
            f"cuda:{count - 1}"
        )
    return device
