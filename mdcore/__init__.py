"""meshdiffusion core: registry, hook specs, data types and pipelines."""

__version__ = "0.1.0"

from mdcore.errors import MdError, MeshError  # noqa: E402
from mdcore.hookspecs import hookimpl  # noqa: E402
from mdcore.mesh import Mesh  # noqa: E402
from mdcore.registry import (  # noqa: E402
    KINDS,
    PluginError,
    Registry,
    UnknownComponentError,
    describe,
    get,
    names,
)
from mdcore.tetgrid import TetGrid  # noqa: E402

__all__ = [
    "KINDS",
    "Mesh",
    "MdError",
    "MeshError",
    "PluginError",
    "Registry",
    "TetGrid",
    "UnknownComponentError",
    "__version__",
    "describe",
    "get",
    "hookimpl",
    "names",
]
