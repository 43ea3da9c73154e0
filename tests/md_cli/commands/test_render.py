"""``md render`` and ``md bench render``: a real PNG out, one-line errors, a timing table."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from md_cli.bench.render import bench_mesh, parse_count
from md_cli.main import build_cli
from mdcore import get
from mdcore.errors import MdError
from mdcore.render.png import encode_png


def decode_png(data: bytes) -> np.ndarray:
    """[H, W, C] uint8 of an 8-bit, non-interlaced PNG whose rows all use filter 0."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    width, height, depth, colour, _, _, interlace = header
    assert depth == 8 and interlace == 0
    channels = {0: 1, 2: 3, 6: 4}[colour]
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(height, 1 + width * channels)
    assert np.all(rows[:, 0] == 0)
    return rows[:, 1:].reshape(height, width, channels)


def test_png_round_trip():
    image = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    assert np.array_equal(decode_png(encode_png(image)), image)
    grey = decode_png(encode_png(np.linspace(0, 1, 12).reshape(3, 4)))
    assert grey.shape == (3, 4, 1) and grey[0, 0, 0] == 0 and grey[-1, -1, 0] == 255
    with pytest.raises(MdError):
        encode_png(np.zeros((2, 2, 2)))


@pytest.fixture
def mesh_files(tmp_path):
    box = tmp_path / "box.obj"
    ball = tmp_path / "ball.obj"
    trimesh.creation.box((1.0, 0.6, 0.4)).export(box)
    trimesh.creation.icosphere(2).export(ball)
    return box, ball


def test_md_render_writes_a_contact_sheet(mesh_files, tmp_path):
    out = tmp_path / "sheets" / "sheet.png"
    args = ["render", *map(str, mesh_files), "-o", str(out), "--views", "3", "--size", "32"]
    result = CliRunner().invoke(build_cli(), args)
    assert result.exit_code == 0, result.output
    pixels = decode_png(out.read_bytes())
    pad = 4
    assert pixels.shape == (2 * 32 + 3 * pad, 3 * 32 + 4 * pad, 3)
    for row in range(2):
        for view in range(3):
            y, x = pad + row * (32 + pad), pad + view * (32 + pad)
            tile = pixels[y : y + 32, x : x + 32]
            shaded = np.any(tile < 250, axis=-1)
            assert 0.15 < shaded.mean() < 0.9  # the mesh fills a good part of each view
            assert len(np.unique(tile[shaded][:, 0])) > 3  # lit, not flat


def test_md_render_bad_mesh_is_one_line(tmp_path):
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    result = CliRunner().invoke(build_cli(), ["render", str(bad), "-o", str(tmp_path / "x.png")])
    assert result.exit_code == 1
    assert result.output.startswith("Error:") and "Traceback" not in result.output
    assert not (tmp_path / "x.png").exists()


def test_views_rendered_a_few_at_a_time_equal_all_at_once(mesh_files):
    """Renders of more pixels than RENDER_CHUNK_PIXELS go in chunks: the same images."""
    import torch

    from mdcore.geometry.mesh_io import load_mesh
    from mdcore.render.cameras import orbit_cameras
    from mdcore.render.sheets import shaded_render

    mesh = load_mesh(mesh_files[0], normalize=True)
    cameras = orbit_cameras(5, elevation_deg=20.0, radius=2.5)
    whole = shaded_render(mesh, cameras, 24, get("renderer", "torch")(device="cpu"))
    for chunk in (1, 2 * 24 * 24):  # a view a call; two views a call, the last one alone
        parts = shaded_render(
            mesh, cameras, 24, get("renderer", "torch")(device="cpu"), chunk_pixels=chunk
        )
        assert torch.equal(parts, whole)
    assert (whole < 0.98).any(dim=-1).float().mean() > 0.1


def test_a_sheet_too_large_to_hold_is_refused_before_loading(tmp_path):
    missing = [str(tmp_path / f"m{i}.obj") for i in range(3)]  # never read
    args = ["render", *missing, "-o", str(tmp_path / "x.png"), "--views", "64", "--size", "4096"]
    result = CliRunner().invoke(build_cli(), args)
    assert result.exit_code == 1
    assert result.output.strip() == (
        "Error: a sheet of 3 mesh(es) x 64 views of 4096 px would be 262,404 x 12,304 px, over "
        "the 150,000,000 pixels a sheet may have; lower the size or the views, or render fewer "
        "meshes a sheet"
    )
    largest = ["render", str(tmp_path / "m.obj"), "-o", str(tmp_path / "x.png"), "--size", "4096"]
    assert "Error: a sheet" not in CliRunner().invoke(build_cli(), largest).output


def test_parse_count():
    assert parse_count("10k") == 10_000 and parse_count("1m") == 1_000_000
    assert parse_count("2500") == 2500 and parse_count("1.5K") == 1500
    with pytest.raises(MdError):
        parse_count("lots")


def test_bench_mesh_size():
    for tris in (10_000, 100_000):
        assert abs(bench_mesh(tris).num_faces - tris) < 0.1 * tris


def test_md_bench_render_table():
    args = ["bench", "render", "--tris", "2k", "--size", "32", "--backend", "torch", "warp"]
    args += ["--repeats", "1", "--warmup", "0", "--device", "cpu"]
    result = CliRunner().invoke(build_cli(), args)
    assert result.exit_code == 0, result.output
    lines = [line for line in result.stdout.splitlines() if line.strip()]
    assert lines[0].split()[:3] == ["tris", "size", "backend"]
    torch_row, warp_row = lines[1].split(), lines[2].split()
    assert torch_row[2] == "torch" and warp_row[2] == "warp"
    assert all(float(v) > 0 for v in torch_row[4:7]) and float(warp_row[7]) > 0
