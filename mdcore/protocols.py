"""The contract of every component kind, as ``typing.Protocol`` classes.

A plugin's factory (what it hands to ``register`` in a ``md_register_*`` hook) and the object
it returns meet these; docs/plugins.md points here. Nothing here imports torch.

A factory may also carry two attributes that ``auto`` choices read
(:func:`mdcore.registry.pick`): ``supports(device) -> bool`` and ``priority: int``; a
:class:`mdcore.registry.Deferred` factory carries them without importing its code.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from mdcore.diffusion.denoiser import Denoiser, DenoiserFactory
from mdcore.diffusion.sampler import Sampler

if TYPE_CHECKING:
    import numpy as np
    import torch
    import trimesh

    from mdcore.geometry.mesh import Mesh
    from mdcore.geometry.tetgrid import TetGrid
    from mdcore.render.cameras import Cameras
    from mdcore.render.types import RenderOutput

__all__ = [
    "Denoiser",
    "DenoiserFactory",
    "Extractor",
    "ExtractorFactory",
    "GridFactory",
    "Renderer",
    "RendererFactory",
    "Sampler",
    "SamplerFactory",
    "ShapeFamily",
]


@runtime_checkable
class GridFactory(Protocol):
    """``md_register_grids``: builds the grid of resolution R (an int or a preset name)."""

    def __call__(self, resolution: int | str) -> TetGrid: ...


@runtime_checkable
class Extractor(Protocol):
    """A surface extractor: the zero level set of each batch entry, differentiable w.r.t.
    ``sdf`` and ``positions``; topology from the grid's tables."""

    def extract(self, grid: TetGrid, sdf: torch.Tensor, positions: torch.Tensor) -> list[Mesh]:
        """:param sdf: [B, V], > 0 outside. :param positions: [B, V, 3].
        :returns: B meshes, faces wound outward."""
        ...


class ExtractorFactory(Protocol):
    """``md_register_extractors``: called with no arguments."""

    def __call__(self) -> Extractor: ...


@runtime_checkable
class Renderer(Protocol):
    """A differentiable rasterizer (:class:`mdcore.render.backend.Renderer` is the base that
    built-ins extend: a backend only decides visibility)."""

    def render(
        self,
        meshes: Mesh | Sequence[Mesh],
        cameras: Cameras,
        size: int | tuple[int, int],
        layers: int = 2,
    ) -> RenderOutput:
        """Buffers with leading dims [B, K, L] (mesh, view, depth layer)."""
        ...


class RendererFactory(Protocol):
    """``md_register_renderers``: called as ``factory(device=None)``."""

    def __call__(self, device: Any = None) -> Renderer: ...


class SamplerFactory(Protocol):
    """``md_register_samplers``: called with the shared noise schedule and options."""

    def __call__(self, schedule: Any, **options: Any) -> Sampler: ...


class ShapeFamily(Protocol):
    """``md_register_shapes``: one random mesh of the family and the parameters that made it;
    every random number comes from ``rng``."""

    def __call__(self, rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict[str, Any]]: ...
