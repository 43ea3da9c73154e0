"""``md eval``: MMD, COV, 1-NNA (CD and EMD) and JSD of generated shapes against references."""

from __future__ import annotations

import json
from pathlib import Path

import click

from md_cli.options import device_option
from md_cli.progress import shape_bar

#: mdcore.eval.emd.EMD_METHODS, spelt out: that module imports torch, which md --help need not
#: wait for (a test keeps the two equal)
EMD_METHODS = ("approx", "exact")


@click.command("eval")
@click.argument("gen", type=click.Path(path_type=Path))
@click.argument("ref", type=click.Path(path_type=Path))
@click.option(
    "--points",
    default=2048,
    show_default=True,
    type=click.IntRange(1, 16384),
    help="Points per shape: sampled by area on a mesh, drawn from a cloud (the EMD holds "
    "points x points matrices).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the seven metrics as JSON.")
@device_option
@click.option(
    "--emd",
    type=click.Choice(EMD_METHODS),
    default="approx",
    show_default=True,
    help="approx: an auction within 1% of the least matching, batched on --device; "
    "exact: scipy's Hungarian method, on the CPU.",
)
@click.option(
    "--seed", default=0, show_default=True, type=click.IntRange(0), help="Seed of the points."
)
def command(gen: Path, ref: Path, points: int, as_json: bool, device, emd: str, seed: int) -> None:
    """Compare the generated shapes in GEN with the reference shapes in REF.

    Prints MMD, COV and 1-NNA under the Chamfer distance and under EMD, and JSD, as
    PointFlow and MeshDiffusion report them: MMD-CD x10^3, MMD-EMD x10^2, COV and 1-NNA in
    %, JSD x10^3 (docs/eval.md defines each). Lower MMD and JSD are better, COV higher,
    1-NNA closer to 50%.

    GEN and REF are folders, searched recursively, of meshes (.obj .off .ply .stl .glb
    .gltf) and .npy point clouds of shape [N, 3]; other files are skipped, so the folder md
    sample wrote can be GEN as it is. Every shape is centred on its bounding box and scaled
    to longest side 1, then a mesh is sampled by area and a cloud subsampled to --points.
    The same --seed draws the points of both folders.

    --emd exact costs about a second a pair at 2048 points (cubic in --points), and there
    are about (N_gen + N_ref)^2 / 2 pairs: keep it to a few dozen shapes a side.

    \b
    Example:
      md sample runs/chairs --n 64 --out samples
      md eval samples chairs --device cuda
      md eval samples chairs --points 512 --emd exact --json
    """
    from mdcore.eval.generative import SCALES, evaluate
    from mdcore.eval.shapes import find_shapes, load_shapes

    gen_paths, ref_paths = find_shapes(gen), find_shapes(ref)
    with shape_bar(len(gen_paths) + len(ref_paths), "load") as bar:
        gen_clouds = load_shapes(gen_paths, points, seed=seed, on_shape=lambda: bar.update(1))
        ref_clouds = load_shapes(ref_paths, points, seed=seed, on_shape=lambda: bar.update(1))
    total = len(gen_paths) + len(ref_paths)
    with shape_bar(total, "eval") as bar:
        metrics = evaluate(
            gen_clouds,
            ref_clouds,
            emd=emd,
            device=device,
            on_progress=lambda share: bar.update(share * total),
        ).as_dict()
    if as_json:
        click.echo(json.dumps(metrics, indent=2))
        return
    click.echo(
        f"{len(gen_paths)} generated vs {len(ref_paths)} reference shapes, "
        f"{points} points each, EMD {emd}"
    )
    click.echo(f"{'metric':<8} {'value':>9}  scale")
    for name, value in metrics.items():
        click.echo(f"{name:<8} {value:>9.3f}  {SCALES[name][1]}")
