"""Property tests of mesh I/O: random meshes round-trip through every written format, and
whatever bytes a mesh file holds, reading it raises nothing but MeshError."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from mdcore.errors import MeshError
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.mesh_io import READ_FORMATS, WRITE_FORMATS, load_trimesh, save_mesh

hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies

SETTINGS = hypothesis.settings(
    max_examples=int(os.environ.get("MD_HYPOTHESIS_EXAMPLES", "60")),
    deadline=None,
    database=None,
    suppress_health_check=[hypothesis.HealthCheck.too_slow],
)


@st.composite
def meshes(draw):
    """A triangle soup of random vertices (distinct, finite) and faces of three distinct
    vertices each, every vertex used."""
    n = draw(st.integers(3, 24))
    seed = draw(st.integers(0, 2**32 - 1))
    scale = draw(st.sampled_from([1e-3, 1.0, 250.0]))
    rng = np.random.default_rng(seed)
    verts = rng.uniform(-1, 1, (n, 3)) * scale
    faces = [rng.permutation(n)[:3] for _ in range(draw(st.integers(1, 20)))]
    faces = np.array(faces + [np.roll(np.arange(n), -i)[:3] for i in range(0, n, 3)])
    return verts, faces


def round_trip(verts: np.ndarray, faces: np.ndarray, suffix: str, as_mesh: bool):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"m{suffix}"
        given = Mesh(torch.from_numpy(verts), torch.from_numpy(faces))
        save_mesh(given if as_mesh else given.to_trimesh(), path)
        back = load_trimesh(path)
        return np.asarray(back.vertices), np.asarray(back.faces)


@SETTINGS
@hypothesis.given(meshes(), st.sampled_from(sorted(WRITE_FORMATS)), st.booleans())
def test_random_meshes_round_trip_face_by_face(mesh, suffix, as_mesh):
    verts, faces = mesh
    back_verts, back_faces = round_trip(verts, faces, suffix, as_mesh)
    assert back_faces.shape == faces.shape
    # same triangles in the same order, corners in the same order (winding kept)
    scale = np.abs(verts).max()
    rtol = 1e-6 if suffix == ".glb" else 1e-7  # glTF stores float32; OBJ 8 digits
    np.testing.assert_allclose(back_verts[back_faces], verts[faces], rtol=0, atol=rtol * scale)
    assert len(back_verts) == len(np.unique(faces))


def loads_or_mesh_error(data: bytes, suffix: str) -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"m{suffix}"
        path.write_bytes(data)
        try:
            mesh = load_trimesh(path)
        except MeshError as exc:
            assert str(exc).startswith(f"{path}: ") and "\n" not in str(exc)
            return
    # whatever loads is a usable mesh: finite vertices, faces indexing them
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    assert len(faces) > 0 and np.isfinite(verts).all()
    assert faces.min() >= 0 and faces.max() < len(verts)


@SETTINGS
@hypothesis.given(st.binary(max_size=600), st.sampled_from(sorted(READ_FORMATS)))
def test_random_bytes_only_raise_mesh_error(data, suffix):
    loads_or_mesh_error(data, suffix)


NUMBERS = st.one_of(
    st.integers(-5, 40).map(str),
    st.floats(allow_nan=True, allow_infinity=True, width=32).map(repr),
    st.sampled_from(["nan", "inf", "-inf", "1e999", "", "x", "0x10", "1/2/3", "-0"]),
)
OBJ_LINES = st.one_of(
    st.tuples(st.just("v"), NUMBERS, NUMBERS, NUMBERS),
    st.tuples(st.just("f"), NUMBERS, NUMBERS, NUMBERS),
    st.tuples(st.sampled_from(["vn", "vt", "o", "g", "usemtl", "mtllib", "s", "f"]), NUMBERS),
    st.tuples(st.text(max_size=6)),
)
HEADERS = {
    ".off": "OFF\n3 1 0\n",
    ".ply": "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n",
}


@pytest.mark.filterwarnings("ignore:invalid value encountered in cast:RuntimeWarning")
@SETTINGS
@hypothesis.given(st.lists(OBJ_LINES, max_size=25), st.sampled_from([".obj", ".off", ".ply"]))
def test_random_mesh_like_text_only_raises_mesh_error(lines, suffix):
    if suffix == ".obj":
        body = "\n".join(" ".join(parts) for parts in lines)
    else:  # the numbers without OBJ's keywords, behind a header that declares 3 + 1 rows
        body = HEADERS[suffix] + "\n".join(" ".join(p[1:]) for p in lines if len(p) > 1)
    loads_or_mesh_error(body.encode(), suffix)
