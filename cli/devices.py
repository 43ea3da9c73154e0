"""Resolving ``auto`` for devices, extractors and renderers."""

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
    if device.type == "cuda" and not torch.cuda.is_available():
        raise MdError(f"--device {name}: this torch build sees no CUDA device; use --device cpu")
    return device


def pick_renderer(name: str, device: torch.device) -> str:
    if name != "auto":
        return name
    from mdcore.render import default_renderer

    return default_renderer(device)


def pick_extractor(name: str, device: torch.device) -> str:
    """``auto`` is the torch extractor: on the CPU it is 3x faster than the Warp one at R=64
    (docs/benchmarks.md); Warp on a GPU has not been measured, so it stays opt-in there."""
    return "marching-tets" if name == "auto" else name


def make_fitter(
    grid, config, device: torch.device, renderer: str = "auto", extractor: str = "auto"
):
    """A :class:`mdcore.fit.Fitter` with the named (or ``auto``) extractor and renderer."""
    from mdcore import registry
    from mdcore.fit import Fitter

    return Fitter(
        grid,
        registry.get("extractor", pick_extractor(extractor, device))(),
        registry.get("renderer", pick_renderer(renderer, device))(device=device),
        config,
        device,
    )
