"""Components the command line names, built once, here, at the edge: ``--renderer auto`` and
its kin become the objects that md's core takes."""

from __future__ import annotations

from typing import Any

from mdcore import registry


def extractor(name: str, device: Any):
    """The extractor ``name`` (``auto``: the registry's pick for ``device``)."""
    return registry.get("extractor", registry.pick("extractor", name, device))()


def renderer(name: str, device: Any):
    """The renderer ``name`` (``auto``: the registry's pick for ``device``), on ``device``."""
    return registry.get("renderer", registry.pick("renderer", name, device))(device=device)
