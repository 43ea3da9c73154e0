"""A trained run as a generation pipeline: the torch network as the pipeline's predictor.

:func:`from_run` is the documented edge constructor of the torch side: it resolves the
sampler and extractor a caller names (or ``auto``) and builds the
:class:`~mdcore.diffusion.pipeline.Pipeline` around the run's EMA network.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mdcore import components
from mdcore.diffusion.config import SampleConfig
from mdcore.diffusion.denoiser import check_precision
from mdcore.diffusion.pipeline import Pipeline
from mdcore.train.checkpoint import load_checkpoint


class TorchPredictor:
    """A denoiser network as a pipeline's predictor: no autograd, bf16 autocast when asked,
    x's dtype out, tensors on the network's device.

    On CUDA the network's 5-D weights (3-D convolutions) are made channels-last, in place:
    cuDNN runs them 15-25% faster so (the paper U-Net's compiled forward at R=64, batch 16:
    230 ms against 272 on an H200; docs/benchmarks.md), as compiled training does. With
    ``compile`` the network runs through ``torch.compile`` (minutes first, then faster
    steps), traced with its weights as they are after that.

    :param model: ``forward(x [B, V, 4], t [B]) -> eps [B, V, 4]``, in eval mode.
    :param precision: ``fp32`` or ``bf16``.
    """

    def __init__(self, model: torch.nn.Module, *, precision: str = "fp32", compile: bool = False):
        check_precision(precision)
        self.device = next(model.parameters()).device
        # every step has the same shapes: let cuDNN time its convolution algorithms once
        torch.backends.cudnn.benchmark = self.device.type == "cuda"
        if self.device.type == "cuda":
            model.to(memory_format=torch.channels_last_3d)
        self.model = torch.compile(model) if compile else model
        self.precision = precision

    def __call__(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        bf16 = self.precision == "bf16"
        with torch.no_grad(), torch.autocast(self.device.type, torch.bfloat16, enabled=bf16):
            return self.model(x, t).to(x.dtype)

    def asarray(self, values: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(values)).to(self.device)

    def numpy(self, values: torch.Tensor) -> np.ndarray:
        return values.detach().cpu().numpy()


def from_run(
    run: str | Path,
    config: SampleConfig | None = None,
    *,
    device: torch.device | str = "cpu",
    precision: str = "fp32",
    compile: bool = False,
    ema: bool = True,
) -> Pipeline:
    """The pipeline of a trained run folder (``md train``'s): its EMA network (the raw
    weights with ``ema=False``) on ``device``, the sampler ``config`` names (``auto``: the
    registered samplers' first choice) and the extractor the registry picks for ``device``.

    Example::

        pipeline = from_run("runs/chairs", SampleConfig(steps=50))
        for sample in pipeline.generate(range(4)):
            save_mesh(sample.mesh, f"chair_{sample.seed}.obj")
    """
    config = config or SampleConfig()
    device = torch.device(device)
    checkpoint = load_checkpoint(run, device, ema=ema)
    _, extractor = components.chosen("extractor", "auto", device)
    return Pipeline.create(
        TorchPredictor(checkpoint.model, precision=precision, compile=compile),
        checkpoint.grid,
        checkpoint.schedule,
        sampler=components.chosen("sampler", config.sampler, device),
        extractor=extractor(),
        deform_scale=checkpoint.config.deform_scale,
        config=config,
        about={"run": str(run), "step": checkpoint.config.step},
    )
