"""A trained run as a generation pipeline: the torch network as the pipeline's predictor.

:func:`from_run` is the documented edge constructor of the torch side: it resolves the
sampler and extractor a caller names (or ``auto``) and builds the
:class:`~mdcore.diffusion.pipeline.Pipeline` around the run's EMA network.
"""

from __future__ import annotations

import weakref
from pathlib import Path

import numpy as np
import torch

from mdcore import components
from mdcore.diffusion.config import SampleConfig
from mdcore.diffusion.denoiser import check_precision
from mdcore.diffusion.pipeline import Pipeline
from mdcore.memory import check_batch_bytes, host_free_bytes
from mdcore.train.checkpoint import load_checkpoint


class TorchPredictor:
    """A denoiser network as a pipeline's predictor: no autograd, bf16 autocast when asked,
    x's dtype out, tensors on the network's device.

    On CUDA the network's 5-D weights (3-D convolutions) are made channels-last, in place:
    cuDNN runs them 15-25% faster so (the paper U-Net's compiled forward at R=64, batch 16:
    230 ms against 272 on an H200; docs/benchmarks.md), as compiled training does. With
    ``compile`` the network runs through ``torch.compile`` (minutes first, then faster
    steps), traced with its weights as they are after that.

    :param model: ``forward(x [B, V, 4], t [B]) -> eps [B, V, 4]`` (and ``label`` [B] for
        a model of families), in eval mode.
    :param precision: ``fp32`` or ``bf16``.
    """

    def __init__(self, model: torch.nn.Module, *, precision: str = "fp32", compile: bool = False):
        check_precision(precision)
        self.device = next(model.parameters()).device
        # every step has the same shapes: let cuDNN time its convolution algorithms once
        torch.backends.cudnn.benchmark = self.device.type == "cuda"
        if self.device.type == "cuda":
            model.to(memory_format=torch.channels_last_3d)
        self.network = model
        self.model = torch.compile(model) if compile else model
        self.precision = precision
        self._shape_bytes: int | None = None

    def __call__(
        self, x: torch.Tensor, t: torch.Tensor, label: torch.Tensor | None = None
    ) -> torch.Tensor:
        bf16 = self.precision == "bf16"
        inputs = (x, t) if label is None else (x, t, label)
        with torch.no_grad(), torch.autocast(self.device.type, torch.bfloat16, enabled=bf16):
            return self.model(*inputs).to(x.dtype)

    def check_batch(self, batch: int, vertices: int) -> None:
        """Check, before a call on ``batch`` shapes of ``vertices`` vertices, that the
        device has free at least what the network's layers keep alive at that batch
        (measured once, by one call at batch 1).

        :raises FieldError: it has not; the message says how much is needed and free."""
        if batch == 1:
            return
        free = _free_bytes(self.device)
        if free is None:
            return
        if self._shape_bytes is None:
            self._shape_bytes = self._live_bytes_a_shape(vertices)
        check_batch_bytes(batch, self._shape_bytes, free, _device_name(self.device))

    def _live_bytes_a_shape(self, vertices: int) -> int:
        """The most bytes of layer outputs alive at once in one call at batch 1 (what the
        layers keep, such as a U-Net's skips, and the tensors a layer reads and writes), found
        by hooks on every layer: a call on B shapes needs at least B times this."""
        alive: dict[int, tuple[weakref.ref, int]] = {}
        peak = 0

        def measure(module: torch.nn.Module, inputs: tuple, output: object) -> None:
            nonlocal peak
            outputs = output if isinstance(output, tuple) else (output,)
            for tensor in (*inputs, *outputs):
                if isinstance(tensor, torch.Tensor):
                    storage = tensor.untyped_storage()
                    alive[storage.data_ptr()] = (weakref.ref(tensor), storage.nbytes())
            for key, (ref, _) in list(alive.items()):
                if ref() is None:
                    del alive[key]
            peak = max(peak, sum(size for _, size in alive.values()))

        leaves = [m for m in self.network.modules() if not any(m.children())]
        hooks = [m.register_forward_hook(measure) for m in leaves]
        x = torch.zeros(1, vertices, 4, device=self.device)
        t = torch.zeros(1, dtype=torch.int64, device=self.device)
        bf16 = self.precision == "bf16"
        try:
            # one call of a shape sampling never uses: no cuDNN autotuning for it
            with (
                torch.backends.cudnn.flags(enabled=True, benchmark=False),
                torch.no_grad(),
                torch.autocast(self.device.type, torch.bfloat16, enabled=bf16),
            ):
                self.network(x, t)
        finally:
            for hook in hooks:
                hook.remove()
        return peak

    def asarray(self, values: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(values)).to(self.device)

    def numpy(self, values: torch.Tensor) -> np.ndarray:
        return values.detach().cpu().numpy()


def _free_bytes(device: torch.device) -> int | None:
    """Bytes ``device`` can still allocate: the GPU's free memory and what torch's cache
    holds unused, or the host's."""
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return free + torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
    if device.type == "cpu":
        return host_free_bytes()
    return None


def _device_name(device: torch.device) -> str:
    return "the CPU" if device.type == "cpu" else str(device)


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
        families=checkpoint.config.families,
    )
