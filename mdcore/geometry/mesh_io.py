"""Reading, normalising and writing triangle meshes (through trimesh).

Every reader problem becomes a :class:`~mdcore.errors.MeshError` whose one-line message is
``"<file>: <problem>"``; trimesh's own exceptions never reach the caller.
"""

from __future__ import annotations

import codecs
import os
from pathlib import Path

import numpy as np
import trimesh

from mdcore.atomic import atomic_write_bytes, check_writable
from mdcore.errors import MdError, MeshError, one_line
from mdcore.geometry.mesh import Mesh

#: suffix -> trimesh file type, for reading
READ_FORMATS: dict[str, str] = {
    ".obj": "obj",
    ".off": "off",
    ".ply": "ply",
    ".stl": "stl",
    ".glb": "glb",
    ".gltf": "gltf",
}
#: suffix -> trimesh file type, for writing
WRITE_FORMATS: dict[str, str] = {".obj": "obj", ".ply": "ply", ".glb": "glb"}

#: suffixes whose files trimesh decodes as text; bytes that are not UTF-8 send it to an
#: optional package (charset_normalizer), so md checks the text itself first
TEXT_FORMATS = frozenset({".obj", ".off", ".gltf"})
#: the fixed part of a binary STL: an 80-byte header and a uint32 triangle count
STL_HEADER = 84
#: bytes per triangle of a binary STL
STL_TRIANGLE = 50

#: longest side of a normalised mesh: it sits in [-0.45, 0.45]^3, inside the [-0.5, 0.5]^3 grid
EXTENT = 0.9


def _scene_to_arrays(scene: trimesh.Scene) -> tuple[np.ndarray, np.ndarray]:
    """Every triangle geometry of ``scene`` in the world frame, concatenated."""
    verts: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    offset = 0
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geometry = scene.geometry.get(name)
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue
        v = trimesh.transform_points(np.asarray(geometry.vertices, dtype=np.float64), transform)
        f = np.asarray(geometry.faces, dtype=np.int64)
        if np.linalg.det(transform[:3, :3]) < 0:  # a mirroring transform turns faces inside out
            f = f[:, ::-1]
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(verts), np.concatenate(faces)


def _describe_non_mesh(loaded: object) -> str:
    if isinstance(loaded, trimesh.PointCloud) or (
        isinstance(loaded, trimesh.Scene)
        and any(isinstance(g, trimesh.PointCloud) for g in loaded.geometry.values())
    ):
        return "not a triangle mesh: it holds a point cloud (vertices but no faces)"
    if isinstance(loaded, trimesh.Scene) and not loaded.geometry:
        return "not a mesh: no vertices or faces found (is it really a mesh file?)"
    if isinstance(loaded, trimesh.Scene):
        return "not a triangle mesh: no geometry in it has faces"
    return f"not a triangle mesh: it holds a {type(loaded).__name__}"


def load_trimesh(path: str | os.PathLike) -> trimesh.Trimesh:
    """Read one mesh file into a single validated ``trimesh.Trimesh``.

    Reads .obj .off .ply .stl .glb .gltf. A scene (glTF nodes, a multi-material OBJ) becomes
    one mesh with each node's transform applied; materials and textures are dropped and
    vertices at the same position are merged.

    :raises MeshError: missing, empty, unparseable or non-mesh file, non-finite vertices,
        no faces, out-of-range face indices or an unsupported suffix.
    """
    path = Path(path)
    if not path.exists():
        raise MeshError(f"{path}: file not found")
    if not path.is_file():
        raise MeshError(f"{path}: not a file (a directory?)")
    suffix = path.suffix.lower()
    if suffix not in READ_FORMATS:
        raise MeshError(
            f"{path}: unsupported mesh format {suffix or '(no suffix)'!r}; "
            f"md reads {' '.join(READ_FORMATS)}"
        )
    if path.stat().st_size == 0:
        raise MeshError(f"{path}: empty file (0 bytes)")

    if suffix in TEXT_FORMATS or (suffix == ".stl" and not _is_binary_stl(path)):
        _check_text(path, suffix)
    file_type = READ_FORMATS[suffix]
    options = {"skip_materials": True} if file_type == "obj" else {}
    try:
        loaded = trimesh.load(str(path), file_type=file_type, process=False, **options)
    except UnicodeError:  # text that must be UTF-8 (a PLY header, a GLB's JSON) is not
        raise MeshError(f"{path}: {_not_text(suffix, 'text in it')}") from None
    except ImportError as exc:
        if exc.name == "charset_normalizer":  # trimesh's decoder for text that is not UTF-8
            raise MeshError(f"{path}: {_not_text(suffix, 'text in it')}") from None
        raise MeshError(
            f"{path}: cannot read this {suffix} file: it needs the optional package "
            f"{exc.name or one_line(exc)}, which is not installed"
        ) from None
    except Exception as exc:  # trimesh raises anything from IndexError to KeyError
        raise MeshError(f"{path}: corrupt or unparseable {suffix} file ({one_line(exc)})") from None

    if isinstance(loaded, trimesh.Trimesh):
        verts = np.asarray(loaded.vertices, dtype=np.float64)
        faces = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
    elif isinstance(loaded, trimesh.Scene):
        verts, faces = _scene_to_arrays(loaded)
    else:
        raise MeshError(f"{path}: {_describe_non_mesh(loaded)}")
    if len(faces) == 0:
        if len(verts) == 0 and not isinstance(loaded, trimesh.Trimesh):
            raise MeshError(f"{path}: {_describe_non_mesh(loaded)}")
        raise MeshError(f"{path}: mesh has zero faces ({len(verts)} vertices, no triangles)")
    _check_arrays(path, verts, faces)
    # merge by position only: UV seams and material splits otherwise cut the surface open
    return trimesh.Trimesh(vertices=verts, faces=faces, process=True)


def _not_text(suffix: str, what: str) -> str:
    """Why a file whose ``what`` must be UTF-8 text is not a readable mesh of ``suffix``."""
    return (
        f"not a readable {suffix} file: {what} is not UTF-8, so it holds binary garbage or "
        "text in another encoding (save it as UTF-8)"
    )


def _is_binary_stl(path: Path) -> bool:
    """Whether ``path`` has the size its binary-STL triangle count declares (trimesh's own
    test: what fails it is read as ASCII STL)."""
    size = path.stat().st_size
    if size < STL_HEADER:
        return False
    with path.open("rb") as file:
        file.seek(STL_HEADER - 4)
        count = int.from_bytes(file.read(4), "little")
    return size == STL_HEADER + STL_TRIANGLE * count


def _check_text(path: Path, suffix: str, chunk: int = 2**20) -> None:
    """:raises MeshError: ``path`` is not UTF-8 text (read a chunk at a time, so a large
    file is never held twice)."""
    decoder = codecs.getincrementaldecoder("utf-8")()
    offset = 0  # of the chunk's first byte; the decoder may hold a few bytes before it
    with path.open("rb") as file:
        while True:
            data = file.read(chunk)
            held = len(decoder.getstate()[0])
            try:
                decoder.decode(data, final=not data)
            except UnicodeDecodeError as exc:
                where = f"byte {offset - held + exc.start:,}"
                raise MeshError(f"{path}: {_not_text(suffix, where)}") from None
            if not data:
                return
            offset += len(data)


def _check_arrays(path: Path, verts: np.ndarray, faces: np.ndarray) -> None:
    bad = ~np.isfinite(verts).all(axis=1)
    if bad.any():
        raise MeshError(
            f"{path}: {int(bad.sum())} of {len(verts)} vertices are NaN or infinite "
            f"(first at index {int(np.argmax(bad))})"
        )
    if faces.min() < 0 or faces.max() >= len(verts):
        raise MeshError(
            f"{path}: corrupt faces: vertex index {int(faces.max())} out of range "
            f"for {len(verts)} vertices"
        )
    used = verts[np.unique(faces)]
    if np.ptp(used, axis=0).max() <= 0:
        raise MeshError(f"{path}: degenerate mesh: all vertices coincide")


def normalize(
    mesh: trimesh.Trimesh, *, extent: float = EXTENT
) -> tuple[trimesh.Trimesh, np.ndarray, float]:
    """Centre the bounding box at the origin and scale its longest side to ``extent``.

    :returns: ``(normalised copy, center [3], scale)`` with
        ``normalised = (original - center) * scale``; undo with ``v / scale + center``.
    :raises MeshError: the mesh has no extent (empty, or all vertices coincide).
    """
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    if len(verts) == 0:
        raise MeshError("cannot normalise an empty mesh")
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    longest = float((hi - lo).max())
    if not longest > 0:
        raise MeshError("cannot normalise a mesh whose vertices all coincide")
    center = (lo + hi) / 2.0
    scale = extent / longest
    out = mesh.copy()
    out.vertices = (verts - center) * scale
    return out, center, scale


def load_mesh(path: str | os.PathLike, *, normalize: bool = True) -> Mesh:
    """Read a mesh file as a float32 :class:`Mesh`, normalised into [-0.45, 0.45]^3 by default.

    :raises MeshError: see :func:`load_trimesh`.
    """
    loaded = load_trimesh(path)
    if normalize:
        loaded, _, _ = _normalize(loaded)
    return Mesh.from_trimesh(loaded)


_normalize = normalize  # load_mesh's keyword shadows the function inside its body


def _write_type(path: Path) -> str:
    file_type = WRITE_FORMATS.get(path.suffix.lower())
    if file_type is None:
        raise MdError(
            f"{path}: cannot write {path.suffix or '(no suffix)'!r} files; "
            f"use one of {' '.join(WRITE_FORMATS)}"
        )
    return file_type


def check_mesh_output(path: str | os.PathLike) -> None:
    """Raise now if :func:`save_mesh` could not write ``path`` (suffix, a folder of that name,
    an unwritable folder), so a verb fails before its expensive work."""
    _write_type(Path(path))
    check_writable(path)


def save_mesh(mesh: Mesh | trimesh.Trimesh, path: str | os.PathLike) -> Path:
    """Write ``mesh`` as .obj, .ply (binary) or .glb, chosen by suffix.

    The file appears whole or not at all (temp file + ``os.replace``, see
    :mod:`mdcore.atomic`); missing parent folders are created.

    :returns: the path written.
    :raises MdError: an unsupported suffix or an unwritable path.
    :raises MeshError: NaN or infinite vertices (a file of them opens nowhere).
    """
    path = Path(path)
    file_type = _write_type(path)
    tm = mesh.to_trimesh() if isinstance(mesh, Mesh) else mesh
    bad = ~np.isfinite(np.asarray(tm.vertices)).all(axis=1)
    if bad.any():
        raise MeshError(
            f"{path}: refusing to write a mesh with {int(bad.sum())} NaN or infinite vertices"
        )
    return atomic_write_bytes(path, _encode(tm, file_type))


def _encode(mesh: trimesh.Trimesh, file_type: str) -> bytes:
    if file_type == "obj":
        return _obj_bytes(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    data = mesh.export(file_type=file_type)
    return data if isinstance(data, bytes) else data.encode()


def _obj_bytes(verts: np.ndarray, faces: np.ndarray) -> bytes:
    """Plain ``v``/``f`` OBJ text; faster than trimesh's writer and byte-stable."""
    lines = [f"# meshdiffusion: {len(verts)} vertices, {len(faces)} faces\n"]
    if len(verts):
        lines.append("\n".join(f"v {x:.8g} {y:.8g} {z:.8g}" for x, y, z in verts.tolist()))
        lines.append("\n")
    if len(faces):
        lines.append("\n".join(f"f {a} {b} {c}" for a, b, c in (faces + 1).tolist()))
        lines.append("\n")
    return "".join(lines).encode()
