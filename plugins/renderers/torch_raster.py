"""The ``torch`` renderer plugin; its code (:mod:`md_plugins.renderers.torch_rasterizer`) is
imported when one is first built."""

from __future__ import annotations

from mdcore.hookspecs import hookimpl
from mdcore.registry import Deferred


@hookimpl
def md_register_renderers(register) -> None:
    register(
        "torch",
        Deferred("md_plugins.renderers.torch_rasterizer:TorchRasterizer", priority=10),
        description="pure-torch rasterizer (CPU/CUDA), bbox candidates + scatter amin depth test",
    )
