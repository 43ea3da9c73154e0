"""Procedural shape datasets: reproducible instances of any registered shape family."""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING

import numpy as np

from mdcore.errors import MdError

if TYPE_CHECKING:
    from mdcore.protocols import ShapeFamily


def _family_code(family: str) -> int:
    return int.from_bytes(hashlib.sha256(family.encode()).digest()[:8], "little")


def instance_rng(seed: int, family: str, index: int) -> np.random.Generator:
    """The generator for instance ``index``: depends on (seed, family, index) only, so an
    instance is the same whatever ``--n`` is and whichever instances come before it."""
    return np.random.default_rng(np.random.SeedSequence([seed, _family_code(family), index]))


def split_for(seed: int, index: int, test_fraction: float) -> str:
    """``"test"`` or ``"train"`` by a hash of (seed, index): stable as ``--n`` grows."""
    digest = hashlib.sha256(f"md-split:{seed}:{index}".encode()).digest()
    return "test" if int.from_bytes(digest[:8], "little") / 2**64 < test_fraction else "train"


def make_instance(family: str, make: ShapeFamily, seed: int, index: int):
    """Instance ``index`` of the shape family ``family`` that ``make`` draws (its registered
    factory), checked and normalised into [-0.45, 0.45]^3.

    :returns: ``(trimesh.Trimesh, params dict)``.
    :raises MdError: the family returned something that is not a mesh.
    """
    import trimesh

    from mdcore.geometry.mesh_io import normalize

    mesh, params = make(instance_rng(seed, family, index))
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MdError(f"shape family {family!r} returned no triangle mesh for instance {index}")
    if not np.isfinite(np.asarray(mesh.vertices)).all():
        raise MdError(f"shape family {family!r} returned non-finite vertices for instance {index}")
    mesh, _, _ = normalize(mesh)
    return mesh, params
