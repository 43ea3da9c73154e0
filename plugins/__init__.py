"""The built-in implementations, each module registered through the public hooks.

One subpackage per component kind; the registry finds :data:`BUILTIN_MODULES` through this
distribution's ``meshdiffusion.builtins`` entry point. Every one of them imports without torch:
the components that need it register a :class:`mdcore.registry.Deferred` factory, which
imports their code (``*_network``, ``*_extractor``, ``*_rasterizer``) when first called.
"""

#: modules the registry loads before any third-party entry point, in this order
BUILTIN_MODULES: tuple[str, ...] = (
    "md_plugins.grids.bcc",
    "md_plugins.extractors.marching_tets",
    "md_plugins.extractors.marching_tets_warp",
    "md_plugins.shapes.chair",
    "md_plugins.shapes.table",
    "md_plugins.shapes.lamp",
    "md_plugins.shapes.mug",
    "md_plugins.renderers.torch_raster",
    "md_plugins.renderers.warp_raster",
    "md_plugins.samplers.ddpm",
    "md_plugins.samplers.ddim",
    "md_plugins.samplers.euler_maruyama",
    "md_plugins.samplers.dpm_solver",
    "md_plugins.denoisers.unet3d",
    "md_plugins.denoisers.unet3d_bcc",
    "md_plugins.denoisers.gnn",
)
