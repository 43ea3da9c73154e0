"""Sampling a trained checkpoint with torch: batches of grids, meshes, timings.

The arithmetic is :mod:`mdcore.diffusion.generation`'s (shared with the torch-free runtime);
this module adds the torch side: the denoiser under ``no_grad`` (bf16 autocast if asked),
the registered extractor, and per-sample bookkeeping.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mdcore import registry
from mdcore.diffusion.arrays import SampleStreams
from mdcore.diffusion.denoiser import check_precision
from mdcore.diffusion.generation import grids_to_meshes, sample_grids, seeded_noise
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import MdError
from mdcore.geometry.cleanup import CleanupConfig
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TetGrid


@dataclass(frozen=True)
class SampleConfig:
    """How ``md sample`` samples.

    :ivar sampler: registered sampler name; ``options`` are passed to its factory (``eta``).
    :ivar steps: sampling steps (each pass; refinement runs a second pass).
    :ivar refine: regenerate the offsets with the rounded SDFs held fixed.
    :ivar cleanup: remove small parts and smooth the meshes (None: raw extraction).
    :ivar compile: run the network through ``torch.compile``: minutes of compiling first,
        then each step faster (on a GPU; docs/generation.md says when it pays).
    """

    sampler: str = "ddim"
    steps: int = 100
    options: tuple[tuple[str, Any], ...] = ()
    refine: bool = True
    cleanup: CleanupConfig | None = CleanupConfig()
    precision: str = "fp32"
    batch: int = 8
    seed: int = 0
    extractor: str = "auto"
    compile: bool = False

    def __post_init__(self) -> None:
        check_precision(self.precision)
        if self.batch < 1 or self.steps < 1:
            raise MdError("--batch and --steps must be at least 1")
        check_sampler_options(self.sampler, dict(self.options))


def check_sampler_options(name: str, options: dict[str, Any]) -> None:
    """:raises MdError: the sampler ``name`` takes no option of that name (``eta`` is DDIM's)."""
    parameters = inspect.signature(registry.get("sampler", name)).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return
    for key in options:
        if key not in parameters:
            raise MdError(f"--{key} does not apply to the {name} sampler; drop it")


@dataclass(eq=False)
class Sample:
    """One generated shape: its seed, grid state x [V, 4] (SDFs ±1), mesh, share of time."""

    index: int
    seed: int
    x: torch.Tensor
    mesh: Mesh
    seconds: float


def make_sampler(config: SampleConfig, schedule: NoiseSchedule):
    """The registered sampler with its steps set."""
    sampler = registry.get("sampler", config.sampler)(schedule, **dict(config.options))
    sampler.set_timesteps(config.steps)
    return sampler


def eps_predictor(model: torch.nn.Module, precision: str) -> Callable:
    """``predict_eps(x, t)`` for the generation loop: the network without autograd, in bf16
    autocast when asked, returning x's dtype.

    On CUDA the model's 5-D weights (3-D convolutions) are made channels-last, in place:
    cuDNN runs them 15-25% faster so (the paper U-Net's compiled forward at R=64, batch 16:
    230 ms against 272 on an H200; docs/benchmarks.md), as compiled training does. Call it
    before the first step of a compiled model, which traces the weights as they are then."""
    device_type = next(model.parameters()).device.type
    # every step has the same shapes: let cuDNN time its convolution algorithms once
    torch.backends.cudnn.benchmark = device_type == "cuda"
    if device_type == "cuda":
        model.to(memory_format=torch.channels_last_3d)

    def predict(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=precision == "bf16"):
            return model(x, t).to(x.dtype)

    return predict


@dataclass(frozen=True, eq=False)
class Condition:
    """What every sample of a run is conditioned on by replacement (shape completion).

    :ivar known: [V, 4] grid state, read where ``mask`` holds.
    :ivar mask: [V, 1] (whole vertices) or [V, 4] bool: the known entries.
    :ivar free_last: the first pass's last steps leave the known entries free
        (:func:`~mdcore.diffusion.loop.generate`); refinement holds what that pass left.
    """

    known: torch.Tensor
    mask: torch.Tensor
    free_last: int = 0

    def arguments(self, batch: int, device: torch.device) -> dict[str, Any]:
        """``sample_grids``' conditioning arguments for a batch of ``batch`` samples."""
        return {
            # one row per sample: the replacement's forward noising draws per row
            "known": self.known.to(device).expand(batch, -1, -1),
            "known_mask": self.mask.to(device)[None],
            "free_last": self.free_last,
        }


class Pipeline:
    """A trained network set up to turn noise into grid states and meshes: the sampler with
    its steps, the eps predictor and the registered extractor."""

    def __init__(
        self,
        model: torch.nn.Module,
        grid: TetGrid,
        schedule: NoiseSchedule,
        config: SampleConfig,
        *,
        deform_scale: float,
        device: torch.device,
    ) -> None:
        self.grid = grid
        self.config = config
        self.deform_scale = deform_scale
        self.device = device
        self.sampler = make_sampler(config, schedule)
        name = registry.pick("extractor", config.extractor, device)
        self.extractor = registry.get("extractor", name)()
        self.predict = eps_predictor(
            torch.compile(model) if config.compile else model, config.precision
        )

    def run(
        self,
        x_T: np.ndarray,
        x_R: np.ndarray,
        streams: SampleStreams,
        *,
        condition: Condition | None = None,
        on_step: Callable[[], Any] | None = None,
    ) -> tuple[torch.Tensor, list[Mesh]]:
        """Grid states [B, V, 4] (on the CPU, SDFs ±1) and their meshes, from the noises
        ``x_T`` and ``x_R`` [B, V, 4] (float32) of the two passes; ``streams`` feed every
        stochastic draw, row by row."""
        x_T, x_R = (torch.from_numpy(a).to(self.device) for a in (x_T, x_R))
        held = {} if condition is None else condition.arguments(len(x_T), self.device)
        with torch.no_grad():
            x = sample_grids(
                self.predict,
                self.sampler,
                x_T,
                refine_noise=x_R if self.config.refine else None,
                generator=streams,
                progress=on_step,
                **held,
            )
            meshes = grids_to_meshes(
                self.grid,
                x,
                self.extractor.extract,
                deform_scale=self.deform_scale,
                cleanup=self.config.cleanup,
            )
        return x.cpu(), [mesh.detach().to("cpu") for mesh in meshes]


def sample(
    model: torch.nn.Module,
    grid: TetGrid,
    schedule: NoiseSchedule,
    n: int,
    config: SampleConfig,
    *,
    deform_scale: float,
    device: torch.device,
    condition: Condition | None = None,
    on_step: Callable[[], Any] | None = None,
) -> list[Sample]:
    """``n`` samples in batches of ``config.batch``; sample i starts from the noises of seed
    ``config.seed + i`` and draws from that seed's stream
    (:func:`~mdcore.diffusion.generation.seeded_noise`), whatever its batch. A
    ``condition`` holds the same known entries in every sample (shape completion)."""
    pipeline = Pipeline(model, grid, schedule, config, deform_scale=deform_scale, device=device)
    samples: list[Sample] = []
    for start in range(0, n, config.batch):
        seeds = [config.seed + i for i in range(start, min(n, start + config.batch))]
        began = time.perf_counter()
        x, meshes = pipeline.run(
            *seeded_noise(seeds, grid.num_verts), condition=condition, on_step=on_step
        )
        seconds = (time.perf_counter() - began) / len(seeds)
        for i, (seed, state, mesh) in enumerate(zip(seeds, x, meshes, strict=True)):
            samples.append(Sample(start + i, seed, state, mesh, seconds))
    return samples
