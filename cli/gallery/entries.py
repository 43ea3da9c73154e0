"""What a gallery shows: entries (a tile each), each of one or more panes (a mesh each, side
by side in the viewer: a fit beside its source)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mdcore.geometry.mesh import Mesh


@dataclass(frozen=True)
class Pane:
    """One mesh of an entry.

    :ivar label: what it is: ``sample``, ``source``, ``fit``, ``mesh``.
    :ivar load: reads the mesh when the gallery is built (one entry at a time, so a thousand
        meshes are never held at once); it raises :class:`~mdcore.errors.MdError` when it
        cannot, and the message goes into the page. ``None``: there is no mesh.
    :ivar note: why there is no mesh, when ``load`` is ``None`` (``empty: no surface``).
    """

    label: str
    load: Callable[[], Mesh] | None
    note: str = ""


@dataclass(frozen=True)
class Entry:
    """One tile of the grid.

    :ivar title: its name (``sample 3``, a record's stem, a file's path).
    :ivar caption: a few words under the tile (``seed 3``).
    :ivar fields: the metadata the viewer lists, in order; JSON values.
    :ivar scored: the second pane is a fit of the first: the build adds their normal
        consistency.
    """

    title: str
    panes: list[Pane]
    fields: dict[str, Any] = field(default_factory=dict)
    caption: str = ""
    scored: bool = False


@dataclass(frozen=True)
class Gallery:
    """What a folder holds, ready to build.

    :ivar kind: ``samples``, ``dataset``, ``run`` or ``meshes``.
    :ivar about: one line under the title.
    :ivar loss: a run's training loss, ``{"step": [...], "loss": [...]}``.
    :ivar note: what the reader should know (where a run's samples came from, or how to
        make some).
    """

    kind: str
    title: str
    about: str
    entries: list[Entry]
    loss: dict[str, list] | None = None
    note: str = ""
