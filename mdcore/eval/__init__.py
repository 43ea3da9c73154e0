"""Evaluation: distances between meshes and the generative metrics."""
