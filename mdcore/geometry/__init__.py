"""Geometry: tet grids, meshes with their I/O and clean-up, lattice embedding, the
marching-tets tables and the steps every extractor shares, surface samples, chamfer and
winding numbers."""
