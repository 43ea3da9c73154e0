"""The ``marching-tets`` extractor plugin; its torch code
(:mod:`md_plugins.extractors.marching_tets_extractor`) is imported when one is first built."""

from __future__ import annotations

from mdcore.hookspecs import hookimpl
from mdcore.registry import Deferred


@hookimpl
def md_register_extractors(register) -> None:
    register(
        "marching-tets",
        Deferred("md_plugins.extractors.marching_tets_extractor:MarchingTets", priority=20),
        description="marching tetrahedra in torch on precomputed grid tables (welded mesh)",
    )
