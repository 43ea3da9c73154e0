"""The ``warp`` renderer plugin; its Warp kernel (:mod:`md_plugins.renderers.warp_rasterizer`)
is imported when one is first built."""

from __future__ import annotations

from md_plugins.warp_runtime import warp_supports
from mdcore.hookspecs import hookimpl
from mdcore.registry import Deferred


@hookimpl
def md_register_renderers(register) -> None:
    register(
        "warp",
        Deferred(
            "md_plugins.renderers.warp_rasterizer:WarpRasterizer",
            priority=20,
            supports=warp_supports,
        ),
        description="NVIDIA Warp rasterizer kernel (CPU/CUDA), atomic-min depth test",
    )
