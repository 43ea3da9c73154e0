"""``md bench extract``: the table, the baseline's agreement, skipped rows and errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from md_cli.bench import extract as bench_extract
from md_cli.bench.classic_marching_tets import ClassicMarchingTets
from md_cli.main import build_cli
from md_plugins.extractors import marching_tets_warp_extractor
from md_plugins.grids.bcc import build
from mdcore.errors import MdError


@pytest.fixture(scope="module")
def cli():
    return build_cli()


def run(cli, *args: str):
    return CliRunner().invoke(cli, ["bench", "extract", *args])


def rotated(faces: torch.Tensor) -> set[tuple[int, int, int]]:
    """Faces rotated to start at their smallest index (keeping the winding), as a set."""
    f = faces.numpy()
    first = f.argmin(1)[:, None]
    return set(map(tuple, np.take_along_axis(f, (first + np.arange(3)) % 3, axis=1)))


def table(output: str) -> list[list[str]]:
    return [line.split() for line in output.strip().splitlines()]


def test_table_has_baseline_and_ratios(cli):
    result = run(
        cli,
        "--res",
        "8",
        "16",
        "--backend",
        "marching-tets",
        "marching-tets-warp",
        "--device",
        "cpu",
        "--repeats",
        "2",
    )
    assert result.exit_code == 0, result.output
    header, *rows = table(result.stdout)
    assert header == ["grid", "backend", "device", "ms", "faces", "ratio"]
    # the baseline's name has a space in it: rejoin it
    rows = [[r[0], " ".join(r[1:3]), *r[3:]] if r[1] == "classic" else r for r in rows]
    assert [(r[0], r[1]) for r in rows] == [
        (grid, backend)
        for grid in ("bcc-8", "bcc-16")
        for backend in (bench_extract.BASELINE, "marching-tets", "marching-tets-warp")
    ]
    for grid in ("bcc-8", "bcc-16"):
        mine = [r for r in rows if r[0] == grid]
        assert all(r[2] == "cpu" for r in mine)
        ms = [float(r[3]) for r in mine]
        assert all(m > 0 for m in ms)
        assert len({r[4] for r in mine}) == 1 and int(mine[0][4]) > 0  # same surface everywhere
        ratios = [float(r[5].rstrip("x")) for r in mine]
        assert ratios[0] == 1.0
        for m, ratio in zip(ms[1:], ratios[1:], strict=True):
            # ms is printed to 0.01 and the ratio to 0.1: bound the exact ratio by both
            low = (ms[0] - 0.005) / (m + 0.005) - 0.05
            high = (ms[0] + 0.005) / max(m - 0.005, 1e-9) + 0.05
            assert low <= ratio <= high


def test_unavailable_backend_is_a_skipped_row(cli, monkeypatch):
    def no_warp():
        raise MdError("marching-tets-warp needs warp-lang (No module named 'warp')")

    monkeypatch.setattr(marching_tets_warp_extractor, "_import_warp", no_warp)
    result = run(cli, "--res", "8", "--backend", "marching-tets-warp", "--repeats", "1")
    assert result.exit_code == 0, result.output
    last = result.stdout.strip().splitlines()[-1]
    assert last.startswith("bcc-8") and "marching-tets-warp" in last
    assert "skipped: marching-tets-warp needs warp-lang" in last


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--res", "7"], "even integer >= 4"),
        (["--res", "8", "--backend", "nope"], "unknown extractor 'nope'"),
    ],
)
def test_bad_input_is_one_error_line(cli, args, message):
    result = run(cli, *args)
    assert result.exit_code == 1
    assert message in result.output and "Traceback" not in result.output


def test_classic_baseline_gives_the_same_mesh():
    grid = build(16)
    g = torch.Generator().manual_seed(0)
    sdf = torch.randn(2, grid.num_verts, generator=g)
    positions = grid.tensors().verts + 0.1 * grid.spacing * torch.randn(
        2, grid.num_verts, 3, generator=g
    )
    classic = ClassicMarchingTets(torch.device("cpu")).extract(grid, sdf, positions)
    from md_plugins.extractors.marching_tets_extractor import MarchingTets

    tables = MarchingTets().extract(grid, sdf, positions)
    for baseline, mesh in zip(classic, tables, strict=True):
        # both number the crossing edges in sorted order, so the vertices agree row by row
        torch.testing.assert_close(baseline.verts, mesh.verts, rtol=0, atol=0)
        assert rotated(baseline.faces) == rotated(mesh.faces)
        assert baseline.faces.shape == mesh.faces.shape
