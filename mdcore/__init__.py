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

#: public names of the pipeline modules, imported on first use so that ``import mdcore``
#: (and every ``md`` command) does not pay for trimesh and friends up front
_LAZY = {
    "mdcore.mesh_io": ("load_mesh", "load_trimesh", "normalize", "save_mesh"),
    "mdcore.mesh_cleanup": (
        "CleanupConfig",
        "laplacian_smooth",
        "postprocess",
        "remove_small_components",
    ),
    "mdcore.lattice": ("from_lattice", "site_mask", "to_lattice"),
    "mdcore.cameras": ("Cameras", "fixed_cameras", "look_at", "orbit_cameras", "random_cameras"),
    "mdcore.render": (
        "BACKGROUND_DEPTH",
        "RenderOutput",
        "Renderer",
        "interpolate",
        "make_renderer",
        "shade",
    ),
    "mdcore.image": ("render_sheet", "write_png"),
    "mdcore.records": ("GridRecord", "Manifest", "RecordError", "load_record", "save_record"),
    "mdcore.record_mesh": ("record_to_mesh",),
    "mdcore.fit": ("FitConfig", "Fitter", "fit_config"),
    # fit_dataset() itself stays in its module: the submodule of that name would shadow it
    "mdcore.fit_dataset": ("FitSummary", "Shard", "find_sources"),
}
_LAZY_OWNER = {name: module for module, names in _LAZY.items() for name in names}


def __getattr__(name: str):
    module = _LAZY_OWNER.get(name)
    if module is None:
        raise AttributeError(f"module 'mdcore' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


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
    *_LAZY_OWNER,
]
