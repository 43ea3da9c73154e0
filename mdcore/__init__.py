"""meshdiffusion core: registry, hook specs, component contracts, data types and pipelines.

``import mdcore`` needs no torch: what is imported here is torch-free. The pipelines live in
one subpackage per stage and are imported from there:

* ``mdcore.geometry`` — mesh I/O and clean-up, lattice embedding, marching-tets tables,
  surface sampling and chamfer, procedural shape instances
* ``mdcore.render`` — cameras, the rasterizer front end, interpolation, antialiasing,
  shading, PNG and preview sheets
* ``mdcore.fit`` — fitting grids to meshes, one shape or a dataset
* ``mdcore.records`` — grid record files and the dataset manifest
* ``mdcore.diffusion`` — noise schedule, sampler step arithmetic, the generation loop
* ``mdcore.train`` and ``mdcore.eval`` — training and metrics
"""

__version__ = "0.1.0"

from mdcore.errors import FieldError, MdError, MeshError
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TetGrid
from mdcore.hookspecs import hookimpl
from mdcore.registry import (
    KINDS,
    PluginError,
    Registry,
    UnknownComponentError,
    describe,
    get,
    names,
    pick,
)

__all__ = [
    "KINDS",
    "FieldError",
    "MdError",
    "Mesh",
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
    "pick",
]
