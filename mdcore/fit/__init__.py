"""Fitting: a tet-grid state per shape whose extracted surface matches the mesh, for one
batch (``fitter``) or a whole dataset with its manifest (``dataset``)."""
