"""``md bench extract``: time surface extractors against the classic DMTet algorithm.

The baseline row is the classic DMTet extraction
(:mod:`md_cli.bench.classic_marching_tets`, a per-call ``torch.unique``); the registered
extractors use precomputed grid tables instead; the ratio column says how many times faster
than the baseline each one is.
"""

from __future__ import annotations

import sys

import click
import torch
from tqdm import tqdm

import mdcore
from md_cli.bench.classic_marching_tets import ClassicMarchingTets
from md_cli.bench.table import Measured, measured_table, median_ms
from md_cli.options import ManyValues, component_option, device_option
from mdcore import registry
from mdcore.errors import MdError
from mdcore.geometry.tetgrid import TetGrid

BASELINE = "classic (unique)"
DEFAULT_BACKENDS = ("marching-tets", "marching-tets-warp")


def bench_sdf(positions: torch.Tensor) -> torch.Tensor:
    """A smooth closed surface: a sphere of radius 0.3 with a low-frequency ripple.

    :param positions: [..., 3]; :returns: [...].
    """
    ripple = torch.sin(5 * positions).prod(-1)
    return positions.norm(dim=-1) - 0.3 + 0.03 * ripple


def _time_backend(name: str, grid: TetGrid, sdf, positions, device, repeats) -> Measured:
    row = Measured({"grid": grid.key, "backend": name, "device": str(device)})
    try:
        extractor = (
            ClassicMarchingTets(device) if name == BASELINE else mdcore.get("extractor", name)()
        )
        result = extractor.extract(grid, sdf, positions)
    except MdError as exc:
        return row.skip(exc)
    row.values["ms"] = median_ms(
        lambda: extractor.extract(grid, sdf, positions), device, 2, repeats
    )
    row.values["faces"] = sum(mesh.num_faces for mesh in result)
    return row


def format_table(rows: list[Measured], baselines: dict[str, float]) -> str:
    def ratio(row: Measured) -> str:
        return f"{baselines[row.labels['grid']] / row.values['ms']:.1f}x"

    return measured_table(rows, {"ms": ".2f", "faces": "d"}, ("ratio", ratio))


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
@component_option("grid")
@device_option
@click.option(
    "--repeats", type=click.IntRange(min=1), default=10, show_default=True, help="timed calls."
)
@click.option(
    "--batch", type=click.IntRange(min=1), default=1, show_default=True, help="shapes per call."
)
def command(
    resolutions: tuple[str, ...],
    backends: tuple[str, ...],
    grid: str,
    device,
    repeats: int,
    batch: int,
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
    torch_device = device
    for name in backends:
        mdcore.get("extractor", name)  # an unknown name fails before any timing
    make_grid = mdcore.get("grid", registry.pick("grid", grid, device))
    grids = [make_grid(r) for r in resolutions]

    rows: list[Measured] = []
    baselines: dict[str, float] = {}
    names = (BASELINE, *backends)
    with tqdm(
        total=len(grids) * len(names), desc="bench extract", file=sys.stderr, leave=False
    ) as bar:
        for grid in grids:
            positions = grid.tensors(torch_device).verts.expand(batch, -1, -1).contiguous()
            sdf = bench_sdf(positions)
            for name in names:
                bar.set_postfix_str(f"{grid.key} {name}")
                row = _time_backend(name, grid, sdf, positions, torch_device, repeats)
                if name == BASELINE:
                    baselines[grid.key] = row.values["ms"]
                rows.append(row)
                bar.update()
    click.echo(format_table(rows, baselines))
