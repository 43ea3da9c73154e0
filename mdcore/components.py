"""Where mdcore meets the plugin registry.

Core code takes its components as objects, built at the edge: the command line, or a
documented constructor such as :func:`mdcore.diffusion.torch_pipeline.from_run`. The only
names core code resolves itself are those a file records (a grid record's grid, a run's grid
and denoiser), through :func:`named`; a constructor of the edge resolves a caller's choice
(a name, or ``auto``) through :func:`chosen`. tests/mdcore/test_components.py holds mdcore to
that: no other module reaches the registry.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from mdcore import registry
from mdcore.errors import MdError
from mdcore.registry import UnknownComponentError


def named(kind: str, name: str, *, where: str | Path) -> Callable[..., Any]:
    """The factory of the ``kind`` component a file names.

    :param where: the file, for the error when no installed plugin provides the component.
    """
    try:
        return registry.get(kind, name)
    except UnknownComponentError:
        known = ", ".join(registry.names(kind)) or "(none registered)"
        raise MdError(
            f"{where} names {kind} {name!r}, which no installed plugin provides (known: "
            f"{known}); install the plugin that registers it"
        ) from None


def chosen(kind: str, name: str, device: Any) -> tuple[str, Callable[..., Any]]:
    """The ``kind`` component a caller chose: a registered name, or ``auto`` for the one the
    registered components rank first on ``device`` (:meth:`mdcore.registry.Registry.pick`).

    :returns: the name and its factory.
    """
    picked = registry.pick(kind, name, device)
    return picked, registry.get(kind, picked)
