"""``md bench extract``: time surface extractors against the classic DMTet algorithm.

The baseline row is marching tetrahedra as the original MeshDiffusion / nvdiffrec DMTet code
does it: every call finds the tets that straddle the surface, gathers their six edges, sorts
them and numbers the crossing ones with ``torch.unique(..., return_inverse=True)``. The
registered extractors use precomputed grid tables instead; the ratio column says how many
times faster than the baseline each one is.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import click
import torch
from tqdm import tqdm

import mdcore
from md_cli.bench_report import median_ms, text_table
from md_cli.devices import pick_device
from md_cli.options import ManyValues
from md_plugins.marching_tets import CASE_COUNT, CASE_TRIANGLES
from mdcore.errors import MdError
from mdcore.tetgrid import TET_EDGE_PAIRS, TetGrid

BASELINE = "classic (unique)"
DEFAULT_BACKENDS = ("marching-tets", "marching-tets-warp")


class ClassicMarchingTets:
    """The per-call ``torch.unique`` algorithm, one shape at a time (a baseline only)."""

    def __init__(self, device: torch.device) -> None:
        self.pairs = torch.tensor(TET_EDGE_PAIRS, device=device)
        self.triangles = CASE_TRIANGLES.to(device)
        self.count = CASE_COUNT.to(device)
        self.weights = torch.tensor([1, 2, 4, 8], device=device)

    def extract(
        self, grid: TetGrid, sdf: torch.Tensor, positions: torch.Tensor
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """[(verts [N, 3], faces [F, 3])] per batch entry of sdf [B, V], positions [B, V, 3]."""
        tets = grid.tets.to(sdf.device)
        return [self._one(tets, s, p) for s, p in zip(sdf, positions, strict=True)]

    def _one(self, tets: torch.Tensor, sdf: torch.Tensor, positions: torch.Tensor):
        inside = sdf < 0
        occupancy = inside[tets]  # [T, 4]
        occupied = occupancy.sum(-1)
        valid = (occupied > 0) & (occupied < 4)
        edges = tets[valid][:, self.pairs].reshape(-1, 2)
        edges = edges.sort(dim=1).values
        unique, inverse = torch.unique(edges, dim=0, return_inverse=True)
        crossing = inside[unique].sum(-1) == 1
        number = torch.full((unique.shape[0],), -1, dtype=torch.int64, device=sdf.device)
        number[crossing] = torch.arange(int(crossing.sum()), device=sdf.device)
        tet_vertex = number[inverse].reshape(-1, 6)

        ends = unique[crossing]
        s = sdf[ends]
        p = positions[ends]
        verts = (p[:, 0] * s[:, 1:] - p[:, 1] * s[:, :1]) / (s[:, 1:] - s[:, :1])

        case = (occupancy[valid] * self.weights).sum(-1)
        count = self.count[case]
        one, two = count == 1, count == 2
        faces = torch.cat(
            [
                tet_vertex[one].gather(1, self.triangles[case[one], :3]),
                tet_vertex[two].gather(1, self.triangles[case[two]]).reshape(-1, 3),
            ]
        )
        return verts, faces


def bench_sdf(positions: torch.Tensor) -> torch.Tensor:
    """A smooth closed surface: a sphere of radius 0.3 with a low-frequency ripple.

    :param positions: [..., 3]; :returns: [...].
    """
    ripple = torch.sin(5 * positions).prod(-1)
    return positions.norm(dim=-1) - 0.3 + 0.03 * ripple


@dataclass
class Row:
    grid: str
    backend: str
    device: str
    ms: float | None = None
    faces: int | None = None
    note: str = ""


def _time_backend(name: str, grid: TetGrid, sdf, positions, device, repeats) -> Row:
    row = Row(grid.key, name, str(device))
    try:
        extractor = (
            ClassicMarchingTets(device) if name == BASELINE else mdcore.get("extractor", name)()
        )
        result = extractor.extract(grid, sdf, positions)
    except MdError as exc:
        row.note = f"skipped: {exc}"
        return row
    if name == BASELINE:
        row.faces = sum(int(faces.shape[0]) for _, faces in result)
    else:
        row.faces = sum(mesh.num_faces for mesh in result)
    row.ms = median_ms(lambda: extractor.extract(grid, sdf, positions), device, 2, repeats)
    return row


def format_table(rows: list[Row], baselines: dict[str, float]) -> str:
    header = ("grid", "backend", "device", "ms", "faces", "ratio")
    lines = [header]
    for row in rows:
        if row.ms is None:
            lines.append((row.grid, row.backend, row.device, "-", "-", row.note))
            continue
        ratio = baselines[row.grid] / row.ms
        lines.append(
            (row.grid, row.backend, row.device, f"{row.ms:.2f}", str(row.faces), f"{ratio:.1f}x")
        )
    return text_table(lines)


@click.command("extract")
@click.option(
    "--res",
    "resolutions",
    cls=ManyValues,
    default=("32", "64"),
    show_default=True,
    help="bcc grid resolutions: even R >= 4, or a preset name (default, large).",
)
@click.option(
    "--backend",
    "backends",
    cls=ManyValues,
    default=DEFAULT_BACKENDS,
    show_default=True,
    help="registered extractor names to time against the baseline.",
)
@click.option(
    "--device",
    default="auto",
    show_default=True,
    help="cpu, cuda, cuda:N, or auto (cuda if present).",
)
@click.option(
    "--repeats", type=click.IntRange(min=1), default=10, show_default=True, help="timed calls."
)
@click.option(
    "--batch", type=click.IntRange(min=1), default=1, show_default=True, help="shapes per call."
)
def command(
    resolutions: tuple[str, ...], backends: tuple[str, ...], device: str, repeats: int, batch: int
) -> None:
    """Time surface extraction on bcc grids and print a table.

    Every backend extracts the same smooth surface (a rippled sphere). ms is the median of
    --repeats calls after two warm-up calls (CUDA synchronised); faces is the total over the
    batch; ratio is the baseline's ms divided by the row's (higher is faster). The baseline
    is the classic DMTet extraction with a per-call torch.unique. A backend that cannot run
    on the device is listed as skipped.

    \b
    Example:
      md bench extract --res 32 64 128 --backend marching-tets marching-tets-warp
      md bench extract --res 64 --device cuda --batch 8 --repeats 50
    """
    torch_device = pick_device(device)
    for name in backends:
        mdcore.get("extractor", name)  # an unknown name fails before any timing
    make_grid = mdcore.get("grid", "bcc")
    grids = [make_grid(r) for r in resolutions]

    rows: list[Row] = []
    baselines: dict[str, float] = {}
    names = (BASELINE, *backends)
    with tqdm(
        total=len(grids) * len(names), desc="bench extract", file=sys.stderr, leave=False
    ) as bar:
        for grid in grids:
            positions = grid.verts.to(torch_device).expand(batch, -1, -1).contiguous()
            sdf = bench_sdf(positions)
            for name in names:
                bar.set_postfix_str(f"{grid.key} {name}")
                row = _time_backend(name, grid, sdf, positions, torch_device, repeats)
                if name == BASELINE:
                    baselines[grid.key] = row.ms
                rows.append(row)
                bar.update()
    click.echo(format_table(rows, baselines))
