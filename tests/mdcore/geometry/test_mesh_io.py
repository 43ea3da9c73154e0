"""mesh_io: every format in and out, normalisation, scenes, and one clear error per bad file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from mdcore.atomic import WriteError
from mdcore.errors import MdError, MeshError
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.mesh_io import (
    check_mesh_output,
    load_mesh,
    load_trimesh,
    normalize,
    save_mesh,
)

EXTENTS = np.array([1.0, 2.0, 3.0])
OFFSET = np.array([5.0, -1.0, 2.0])


def _box() -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=EXTENTS)
    box.apply_translation(OFFSET)
    return box


def _write(geometry, path: Path) -> Path:
    """Export with trimesh; a .gltf comes with its side files."""
    if path.suffix == ".gltf":
        for name, data in geometry.export(file_type="gltf").items():
            (path if name == "model.gltf" else path.parent / name).write_bytes(data)
    else:
        geometry.export(path)
    return path


@pytest.mark.parametrize("suffix", [".obj", ".off", ".ply", ".stl", ".glb", ".gltf"])
def test_every_read_format_round_trips(tmp_path: Path, suffix: str) -> None:
    path = _write(_box(), tmp_path / f"box{suffix}")
    mesh = load_trimesh(path)
    assert (len(mesh.vertices), len(mesh.faces)) == (8, 12)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(6.0)
    np.testing.assert_allclose(mesh.bounds, [OFFSET - EXTENTS / 2, OFFSET + EXTENTS / 2])

    raw = load_mesh(path, normalize=False)
    np.testing.assert_allclose(raw.verts.min(0).values.numpy(), OFFSET - EXTENTS / 2, atol=1e-6)

    normed = load_mesh(path)
    assert normed.verts.dtype == torch.float32 and normed.faces.dtype == torch.int64
    lo, hi = normed.verts.min(0).values.numpy(), normed.verts.max(0).values.numpy()
    np.testing.assert_allclose(lo + hi, 0.0, atol=1e-6)  # centred
    np.testing.assert_allclose(hi - lo, 0.9 * EXTENTS / EXTENTS.max(), atol=1e-6)


def test_normalize_returns_the_transform_to_undo_it() -> None:
    box = _box()
    normed, center, scale = normalize(box)
    np.testing.assert_allclose(center, OFFSET)
    assert scale == pytest.approx(0.9 / 3.0)
    np.testing.assert_allclose(normed.extents, 0.9 * EXTENTS / 3.0)
    np.testing.assert_allclose(normed.vertices / scale + center, box.vertices, atol=1e-12)
    np.testing.assert_allclose(box.bounds[0], OFFSET - EXTENTS / 2)  # input left alone
    _, _, half = normalize(box, extent=0.45)
    assert half == pytest.approx(scale / 2)


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_a_scene_is_concatenated_with_its_transforms(tmp_path: Path, suffix: str) -> None:
    scene = trimesh.Scene()
    unit = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    scene.add_geometry(
        unit, geom_name="a", transform=trimesh.transformations.translation_matrix([2, 0, 0])
    )
    scene.add_geometry(
        unit, geom_name="b", transform=trimesh.transformations.translation_matrix([-2, 0, 0])
    )
    mesh = load_trimesh(_write(scene, tmp_path / f"two{suffix}"))
    assert (len(mesh.vertices), len(mesh.faces)) == (16, 24)
    np.testing.assert_allclose(mesh.bounds, [[-2.5, -0.5, -0.5], [2.5, 0.5, 0.5]])
    assert mesh.volume == pytest.approx(2.0)
    assert len(mesh.split(only_watertight=True)) == 2


def test_a_shapenet_style_multi_material_obj_is_one_closed_mesh(tmp_path: Path) -> None:
    # a tetrahedron in two material groups with per-corner uv and normals, whose
    # material file names a texture that is not there
    (tmp_path / "model.mtl").write_text(
        "newmtl red\nKd 1 0 0\nmap_Kd textures/missing.jpg\nnewmtl blue\nKd 0 0 1\n"
    )
    (tmp_path / "model.obj").write_text(
        "mtllib model.mtl\no thing\n"
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
        "vt 0 0\nvt 1 0\nvt 0 1\nvn 0 0 1\n"
        "g part1\nusemtl red\nf 1/1/1 3/3/1 2/2/1\nf 1/1/1 2/2/1 4/3/1\n"
        "g part2\nusemtl blue\nf 1/2/1 4/1/1 3/3/1\nf 2/3/1 3/2/1 4/1/1\n"
    )
    mesh = load_trimesh(tmp_path / "model.obj")
    assert (len(mesh.vertices), len(mesh.faces)) == (4, 4)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(1.0 / 6.0)


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb"])
@pytest.mark.parametrize("as_mesh", [True, False])
def test_save_then_load_keeps_the_geometry(tmp_path: Path, suffix: str, as_mesh: bool) -> None:
    box = _box()
    given = Mesh.from_trimesh(box) if as_mesh else box
    path = save_mesh(given, tmp_path / "deep" / "er" / f"out{suffix}")
    assert path.exists()
    assert sorted(p.name for p in path.parent.iterdir()) == [f"out{suffix}"]  # no temp left
    back = load_trimesh(path)
    assert (len(back.vertices), len(back.faces)) == (8, 12)
    np.testing.assert_allclose(
        np.sort(back.vertices, axis=0), np.sort(box.vertices, axis=0), atol=1e-5
    )
    assert back.volume == pytest.approx(6.0, rel=1e-5)  # winding survives


def test_save_replaces_an_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "m.obj"
    path.write_text("old")
    save_mesh(_box(), path)
    assert load_trimesh(path).volume == pytest.approx(6.0)


def test_save_refuses_an_unknown_suffix(tmp_path: Path) -> None:
    with pytest.raises(MdError, match=r"out\.stl.*'\.stl'.*\.obj \.ply \.glb"):
        save_mesh(_box(), tmp_path / "out.stl")
    assert not list(tmp_path.iterdir())


def test_save_refuses_non_finite_vertices(tmp_path: Path) -> None:
    box = _box()
    box.vertices[3] = [np.nan, 0.0, 0.0]
    with pytest.raises(MeshError, match=r"m\.obj: refusing to write a mesh with 1 NaN"):
        save_mesh(box, tmp_path / "m.obj")
    assert not list(tmp_path.iterdir())


def test_an_unwritable_output_is_refused_before_any_work(tmp_path: Path) -> None:
    (tmp_path / "out.obj").mkdir()
    with pytest.raises(WriteError, match=r"out\.obj: it is a folder; name a file"):
        check_mesh_output(tmp_path / "out.obj")
    with pytest.raises(MdError, match=r"'\.stl'"):
        check_mesh_output(tmp_path / "out.stl")
    check_mesh_output(tmp_path / "new" / "m.ply")  # a missing folder is created
    assert (tmp_path / "new").is_dir()


PLY_POINTS = (
    "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
)
TRIANGLE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"

BAD_FILES = [
    ("empty.obj", "", "empty file"),
    ("garbage.ply", b"\x13\x37" * 100, "corrupt or unparseable .ply file"),
    ("garbage.glb", b"\x00\xff" * 100, "corrupt or unparseable .glb file"),
    ("short.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n", "corrupt or unparseable .off file"),
    ("index.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "corrupt or unparseable .obj file"),
    ("points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "point cloud"),
    ("points.ply", PLY_POINTS, "point cloud"),
    ("notes.obj", "shopping list\nmilk\neggs\n", "not a mesh: no vertices or faces"),
    ("nan.obj", TRIANGLE.replace("v 1 0 0", "v nan 0 0"), "1 of 3 vertices are NaN or infinite"),
    ("inf.obj", TRIANGLE.replace("v 0 1 0", "v 0 inf 0"), "1 of 3 vertices are NaN or infinite"),
    ("nofaces.off", "OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", "zero faces"),
    ("flat.obj", "v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n", "all vertices coincide"),
    ("cloud.xyz", "0 0 0\n1 0 0\n", "unsupported mesh format '.xyz'; md reads .obj .off"),
]


@pytest.mark.parametrize(("name", "content", "problem"), BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_input_names_the_file_and_the_problem(
    tmp_path: Path, name: str, content: str | bytes, problem: str
) -> None:
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    with pytest.raises(MeshError) as caught:
        load_mesh(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: ")
    assert problem in message
    assert "\n" not in message


def test_missing_file_and_folder(tmp_path: Path) -> None:
    with pytest.raises(MeshError, match=r"nothere\.obj: file not found$"):
        load_trimesh(tmp_path / "nothere.obj")
    (tmp_path / "dir.obj").mkdir()
    with pytest.raises(MeshError, match=r"dir\.obj: not a file"):
        load_trimesh(tmp_path / "dir.obj")


def test_gltf_with_a_missing_buffer_is_a_mesh_error(tmp_path: Path) -> None:
    path = _write(_box(), tmp_path / "box.gltf")
    for side in tmp_path.glob("*.bin"):
        side.unlink()
    with pytest.raises(MeshError, match=r"box\.gltf: corrupt or unparseable \.gltf file"):
        load_trimesh(path)


#: bytes of no mesh format (3,000 of them, as the issue's probe used; not a binary STL's size)
GARBAGE = np.random.default_rng(49).bytes(3000)


def _first_bad_byte(data: bytes) -> int:
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as exc:
        return exc.start
    raise AssertionError("the bytes are UTF-8")


def _not_utf8(path: Path, where: str) -> str:
    return (
        f"{path}: not a readable {path.suffix} file: {where} is not UTF-8, so it holds binary "
        "garbage or text in another encoding (save it as UTF-8)"
    )


class _Detector:
    """charset_normalizer as trimesh calls it: a guess of the encoding of any bytes."""

    @staticmethod
    def detect(data: bytes) -> dict:
        return {"encoding": "cp1252", "confidence": 0.5}


@pytest.fixture(params=["missing", "installed"])
def text_decoder(request, monkeypatch):
    """trimesh's optional decoder for text that is not UTF-8: absent (as in md's install)
    or present."""
    import sys

    monkeypatch.setitem(
        sys.modules, "charset_normalizer", None if request.param == "missing" else _Detector
    )
    return request.param


@pytest.mark.parametrize("suffix", [".obj", ".off", ".stl", ".gltf"])
def test_garbage_is_not_a_readable_mesh_whichever_decoder_trimesh_has(
    tmp_path: Path, suffix: str, text_decoder: str
) -> None:
    """The issue's probe: md eval on 3,000 random bytes named .obj blamed a missing module
    ("ModuleNotFoundError: charset_normalizer"); with the module installed trimesh decoded
    them as cp1252 and parsed whatever came out."""
    path = tmp_path / f"garbage{suffix}"
    path.write_bytes(GARBAGE)
    with pytest.raises(MeshError) as caught:
        load_trimesh(path)
    assert str(caught.value) == _not_utf8(path, f"byte {_first_bad_byte(GARBAGE)}")


def test_text_in_another_encoding_names_its_first_foreign_byte(
    tmp_path: Path, text_decoder
) -> None:
    latin = tmp_path / "latin.obj"
    latin.write_bytes(f"# caf\xe9\n{TRIANGLE}".encode("latin-1"))
    with pytest.raises(MeshError) as caught:
        load_trimesh(latin)
    assert str(caught.value) == _not_utf8(latin, "byte 5")
    # read a chunk (1 MiB) at a time: a character split across two chunks is whole text, and
    # the byte counts on across them, held bytes included
    chunk = 2**20
    long = tmp_path / "long.obj"
    long.write_bytes(b"#" * (chunk - 1) + "é".encode() + b"\n" + TRIANGLE.encode() + b"\xff")
    with pytest.raises(MeshError) as caught:
        load_trimesh(long)
    assert str(caught.value) == _not_utf8(long, f"byte {chunk + 2 + len(TRIANGLE):,}")
    split = tmp_path / "split.obj"
    split.write_bytes(b"#" * (chunk - 1) + b"\xc3(" + TRIANGLE.encode())
    with pytest.raises(MeshError) as caught:
        load_trimesh(split)
    assert str(caught.value) == _not_utf8(split, f"byte {chunk - 1:,}")


def test_a_ply_header_that_is_not_utf8_is_not_a_readable_ply(tmp_path: Path, text_decoder) -> None:
    path = tmp_path / "header.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\xff\xfe\n" + GARBAGE)
    with pytest.raises(MeshError) as caught:
        load_trimesh(path)
    assert str(caught.value) == _not_utf8(path, "text in it")


def test_binary_and_ascii_stl_still_load_whichever_decoder_trimesh_has(
    tmp_path: Path, text_decoder
) -> None:
    """A binary STL's 80-byte header may hold anything (exporters put colours there): it is
    not text, and the size its triangle count declares tells the two kinds apart."""
    data = bytearray(_box().export(file_type="stl"))
    data[:80] = bytes(range(176, 256))  # not UTF-8
    binary = tmp_path / "colour.stl"
    binary.write_bytes(bytes(data))
    ascii_stl = tmp_path / "box.stl"
    ascii_stl.write_bytes(_box().export(file_type="stl_ascii").encode())
    for path in (binary, ascii_stl):
        loaded = load_trimesh(path)
        assert len(loaded.faces) == 12 and np.allclose(np.ptp(loaded.vertices, axis=0), EXTENTS)


def test_a_missing_optional_package_is_named(tmp_path: Path, monkeypatch) -> None:
    path = _write(_box(), tmp_path / "box.glb")

    def needs_draco(*args, **kwargs):
        raise ModuleNotFoundError("No module named 'DracoPy'", name="DracoPy")

    monkeypatch.setattr(trimesh, "load", needs_draco)
    with pytest.raises(MeshError) as caught:
        load_trimesh(path)
    assert str(caught.value) == (
        f"{path}: cannot read this .glb file: it needs the optional package DracoPy, which is "
        "not installed"
    )
