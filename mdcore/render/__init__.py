"""Rendering: cameras, the rasterizer front end with its depth-peeling loop, the shared
differentiable interpolation and antialiasing, shading, PNG encoding and preview sheets."""
