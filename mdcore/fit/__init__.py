"""Fitting: a tet-grid state per shape whose extracted surface matches the mesh, for one
batch (``fitter``, on ``targets`` that start from ``initial_sdf``) or a whole dataset with
its manifest (``dataset``); one depth image (``view_camera``, ``depth_view``) as the target
of the one-view fit (``one_view``)."""
