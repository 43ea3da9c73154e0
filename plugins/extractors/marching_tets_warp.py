"""The ``marching-tets-warp`` extractor plugin; its Warp kernels
(:mod:`md_plugins.extractors.marching_tets_warp_extractor`) are imported when one is first
built."""

from __future__ import annotations

from md_plugins.warp_runtime import warp_supports
from mdcore.hookspecs import hookimpl
from mdcore.registry import Deferred


@hookimpl
def md_register_extractors(register) -> None:
    register(
        "marching-tets-warp",
        Deferred(
            "md_plugins.extractors.marching_tets_warp_extractor:MarchingTetsWarp",
            priority=10,
            supports=warp_supports,
        ),
        description="marching tetrahedra with the topology in Warp kernels (CPU or CUDA)",
    )
