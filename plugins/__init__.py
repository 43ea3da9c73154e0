"""The built-in implementations, each module registered through the public hooks."""

#: modules the registry loads before any entry point, in this order
BUILTIN_MODULES: tuple[str, ...] = (
    "md_plugins.bcc",
    "md_plugins.marching_tets",
    "md_plugins.marching_tets_warp",
    "md_plugins.shapes",
    "md_plugins.raster_torch",
    "md_plugins.raster_warp",
)
