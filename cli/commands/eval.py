"""``md eval``: MMD, COV, 1-NNA (CD and EMD) and JSD of generated shapes against references,
each with a bootstrap interval, and the share of valid generated meshes."""

from __future__ import annotations

import json
from pathlib import Path

import click

from md_cli.options import SEED, device_option
from md_cli.progress import shape_bar

#: mdcore.eval.emd.EMD_METHODS, spelt out: that module imports torch, which md --help need not
#: wait for (a test keeps the two equal)
EMD_METHODS = ("approx", "exact")
#: the log md sample writes beside a sample set's meshes: one line per sample, its mesh file
#: and family among the keys
SAMPLE_LOG = "samples.jsonl"


@click.command("eval")
@click.argument("gen", type=click.Path(path_type=Path))
@click.argument("ref", type=click.Path(path_type=Path))
@click.option(
    "--points",
    default=2048,
    show_default=True,
    type=click.IntRange(1, 16384),
    help="Points per shape: sampled by area on a mesh, drawn from a cloud (CD and JSD read "
    "them all).",
)
@click.option(
    "--emd-points",
    default=128,
    show_default=True,
    type=click.IntRange(1, 16384),
    help="Points of each shape the EMD matches (a random subset; at most --points): the "
    "exact EMD is cubic in them.",
)
@click.option(
    "--emd",
    type=click.Choice(("auto", *EMD_METHODS)),
    default="auto",
    show_default=True,
    help="approx: an auction within 1% of the least matching, batched on --device; "
    "exact: scipy's Hungarian method, on the CPU; auto: exact on the CPU, else approx.",
)
@click.option(
    "--draws",
    default=3,
    show_default=True,
    type=click.IntRange(1, 64),
    help="Independent point samplings of every shape: the value is their mean, the "
    "interval spans them.",
)
@click.option(
    "--bootstrap",
    "replicates",
    default=1000,
    show_default=True,
    type=click.IntRange(1, 100_000),
    help="Bootstrap replicates of the 95% intervals (each resamples both sets' shapes).",
)
@click.option(
    "--oracle",
    type=click.Path(path_type=Path),
    help="A second set of real shapes (held out, as many as GEN) scored against REF alike: "
    "what a model that reproduced its data would reach.",
)
@click.option(
    "--family",
    help="Score only GEN's samples of this family: those its samples.jsonl (any under GEN) "
    "lists with it, as md sample --family writes them.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the metrics and settings as JSON.")
@device_option
@click.option(
    "--seed",
    default=0,
    show_default=True,
    type=SEED,
    help="Seed of the points and of the bootstrap.",
)
def command(
    gen: Path,
    ref: Path,
    points: int,
    emd_points: int,
    emd: str,
    draws: int,
    replicates: int,
    oracle: Path | None,
    family: str | None,
    as_json: bool,
    device,
    seed: int,
) -> None:
    """Compare the generated shapes in GEN with the reference shapes in REF.

    Prints MMD, COV and 1-NNA under the Chamfer distance and under EMD, and JSD, as
    PointFlow and MeshDiffusion report them: MMD-CD x10^3, MMD-EMD x10^2, COV and 1-NNA in
    %, JSD x10^3 (docs/eval.md defines each). Lower MMD and JSD are better, COV higher,
    1-NNA closer to 50%. Each comes with a 95% interval: a bootstrap over the shapes of
    both sets and over --draws point samplings, so that two models whose intervals overlap
    are not told apart. For GEN's meshes, the share that are valid samples: watertight, one
    component holding 95% of the area, inside the grid's [-0.5, 0.5]^3.

    GEN and REF are folders, searched recursively, of meshes (.obj .off .ply .stl .glb
    .gltf) and .npy point clouds of shape [N, 3]; other files are skipped, so the folder md
    sample wrote can be GEN as it is. Every shape is centred on its bounding box and scaled
    to longest side 1, then a mesh is sampled by area and a cloud subsampled to --points.
    The same --seed draws the points of all folders.

    GEN made from a model of several families (md sample --family, one folder each) is
    scored whole unless --family NAME picks the samples that samples.jsonl lists with that
    family; md eval says when GEN mixes families. REF (and --oracle) should then hold that
    family's shapes alone.

    100 + 100 shapes at the defaults took 5.5 minutes on a busy 2-core CPU (docs/eval.md),
    the Chamfer distances at 2048 points most of it: fewer --points or --draws, or --device
    cuda, go faster; --oracle adds about as much again.

    \b
    Example:
      md sample runs/chairs --n 100 --out samples
      md eval samples chairs-test --oracle chairs-oracle
      md eval samples chairs-test --device cuda --json > metrics.json
      md eval samples chairs-test --points 512 --draws 1 --bootstrap 200
      md eval demo-out tables-test --family table
    """
    from mdcore.eval.shapes import find_shapes

    sets = {"gen": _gen_shapes(gen, family), "ref": find_shapes(ref)}
    if oracle is not None:
        sets["oracle"] = find_shapes(oracle)
        _warn_of_sizes(len(sets["oracle"]), len(sets["gen"]))
    emd_points = min(emd_points, points)
    if emd == "auto":  # scipy's solver beats the auction on the CPU (docs/eval.md)
        emd = "exact" if device.type == "cpu" else "approx"
    clouds, found = _load(sets, points, draws, seed)
    intervals = _intervals(clouds, emd, emd_points, device, replicates, seed)
    valid = _valid(found, replicates, seed)
    settings = {
        "points": points,
        "emd": emd,
        "emd_points": emd_points,
        "draws": draws,
        "bootstrap": replicates,
        "seed": seed,
        "level": 0.95,
        **({} if family is None else {"family": family}),  # a set of no family: as before
    }
    sizes = {name: len(paths) for name, paths in sets.items()}
    if as_json:
        click.echo(json.dumps(_as_json(settings, sizes, intervals, valid), indent=2))
        return
    _print_table(settings, sizes, intervals, valid)


def _gen_shapes(gen: Path, family: str | None) -> list[Path]:
    """GEN's shape files: all of them, or those of ``family``. Without ``family``, says (on
    stderr) when GEN's samples are of several families.

    :raises FieldError: ``family`` for a GEN without a samples.jsonl, or that no sample of
        GEN is of."""
    from mdcore.errors import FieldError
    from mdcore.eval.shapes import find_shapes

    shapes = find_shapes(gen)
    logged = _sample_families(gen)
    if family is not None and logged is None:
        raise FieldError(
            "family",
            family,
            f"{gen} holds no {SAMPLE_LOG}, so its shapes have no family; give the folder md "
            "sample --family wrote, or drop --family",
        )
    families = logged or {}
    held = {families[path] for path in shapes if path in families}
    if family is None:
        if len(held) > 1:
            click.echo(
                f"Note: {gen} mixes the families {_names(held)}; --family NAME scores one alone",
                err=True,
            )
        return shapes
    if family not in held:
        named = held - {None}
        holds = f"it holds {_names(held)}" if named else "none of its samples has one"
        raise FieldError("family", family, f"no sample of {gen} is of this family; {holds}")
    return [path for path in shapes if families.get(path) == family]


def _sample_families(gen: Path) -> dict[Path, str | None] | None:
    """The family of each mesh file that a samples.jsonl under ``gen`` lists (None: a sample
    of no family); None when ``gen`` holds no samples.jsonl."""
    from mdcore.records.manifest import json_object

    logs = sorted(gen.rglob(SAMPLE_LOG))
    if not logs:
        return None
    found: dict[Path, str | None] = {}
    for log in logs:
        for text in log.read_text(encoding="utf-8", errors="replace").splitlines():
            line = json_object(text) or {}  # a line cut by a kill lists no file
            if isinstance(line.get("mesh"), str):
                family = line.get("family")
                found[log.parent / line["mesh"]] = family if isinstance(family, str) else None
    return found


def _names(held: set[str | None]) -> str:
    """``chair, table``; samples of no family (an unconditional model's) as ``(none)``."""
    names = sorted(name for name in held if name is not None)
    if None in held:
        names.append("(none)")
    return ", ".join(names)


def _warn_of_sizes(oracle: int, gen: int) -> None:
    """Say so when the oracle set is not GEN's size: COV and 1-NNA move with the set size
    (fewer references per generated shape, fewer neighbours), so only an oracle of GEN's
    size is the bar GEN's row should reach."""
    if oracle != gen:
        click.echo(
            f"Warning: --oracle holds {oracle} shapes and GEN {gen}: COV and 1-NNA depend on "
            "the set size, so the oracle's are comparable only at GEN's size",
            err=True,
        )


def _load(sets: dict[str, list[Path]], points: int, draws: int, seed: int):
    """``(name -> [K, N, P, 3] clouds, the failures of each of GEN's meshes)``."""
    from mdcore.eval.shapes import draw_seeds, load_draws
    from mdcore.eval.validity import failures

    found: list[tuple[str, ...]] = []
    clouds = {}
    with shape_bar(sum(map(len, sets.values())), "load") as bar:
        for name, paths in sets.items():
            on_mesh = (lambda _path, mesh: found.append(failures(mesh))) if name == "gen" else None
            clouds[name] = load_draws(
                paths,
                points,
                draw_seeds(seed, draws),
                on_shape=lambda: bar.update(1),
                on_mesh=on_mesh,
            )
    return clouds, found


def _intervals(clouds, emd: str, emd_points: int, device, replicates: int, seed: int):
    """name -> metric -> Interval for GEN (and the oracle) against REF."""
    from tqdm import tqdm

    from mdcore.eval.bootstrap import metric_intervals
    from mdcore.eval.generative import draw_distances

    others = {name: c for name, c in clouds.items() if name != "ref"}
    shapes = sum(c.shape[1] for c in clouds.values())
    with shape_bar(shapes, "distances") as bar:
        found = draw_distances(
            clouds["ref"],
            others,
            emd=emd,
            emd_points=emd_points,
            device=device,
            on_progress=lambda share: bar.update(share * shapes),
        )
    out = {}
    with tqdm(
        total=replicates * len(found), desc="bootstrap", unit="replicate", mininterval=0.5
    ) as bar:
        for name, draws in found.items():
            out[name] = metric_intervals(
                draws, replicates, seed, on_replicate=lambda: bar.update(1)
            )
    return out


def _valid(found: list[tuple[str, ...]], replicates: int, seed: int):
    """The ValidShare of GEN's meshes; None when GEN holds point clouds only."""
    from mdcore.eval.validity import valid_share

    return valid_share(found, replicates, seed) if found else None


def _as_json(settings: dict, sizes: dict, intervals: dict, valid) -> dict:
    """The --json object (docs/eval.md, Output)."""

    def metrics(name: str) -> dict | None:
        if name not in intervals:
            return None
        return {key: iv.as_dict() for key, iv in intervals[name].items()}

    return {
        "settings": settings,
        "shapes": {"gen": sizes["gen"], "ref": sizes["ref"], "oracle": sizes.get("oracle")},
        "metrics": metrics("gen"),
        "oracle": metrics("oracle"),
        "valid": None if valid is None else _valid_as_json(valid),
    }


def _valid_as_json(valid) -> dict:
    return {
        "count": valid.count,
        "meshes": valid.total,
        "share": valid.share.scaled(100).as_dict(),  # in %, as COV
        "failures": valid.failed,
    }


def _print_table(settings: dict, sizes: dict, intervals: dict, valid) -> None:
    from mdcore.eval.generative import SCALES

    oracle = f" (oracle: {sizes['oracle']})" if "oracle" in sizes else ""
    family = f" (family {settings['family']})" if "family" in settings else ""
    click.echo(
        f"{sizes['gen']} generated{family} vs {sizes['ref']} reference shapes{oracle}, "
        f"{settings['points']} points each (EMD: {settings['emd_points']} of them, "
        f"{settings['emd']}), {settings['draws']} draws, {settings['bootstrap']} bootstrap "
        f"replicates, seed {settings['seed']}"
    )
    head = f"{'metric':<10} {'value':>9}  {'95% interval':<22}"
    if "oracle" in intervals:
        head += f" {'oracle':>9}  {'95% interval':<22}"
    click.echo(head + " scale")
    for key, iv in intervals["gen"].items():
        row = f"{key:<10} {_cell(iv)}"
        if "oracle" in intervals:
            row += f" {_cell(intervals['oracle'][key])}"
        click.echo(f"{row} {SCALES[key][1]}")
    if valid is None:
        return
    row = f"{'valid':<10} {_cell(valid.share.scaled(100))}"
    if "oracle" in intervals:
        row += " " * 34
    click.echo(f"{row} %  ({valid.count} of {valid.total} meshes)")
    for kind, count in valid.failed.items():
        click.echo(f"{kind:<10} {count:>9}")


def _cell(iv) -> str:
    """A value and its interval, as the table's columns: 9 + 2 + 22 characters."""
    interval = f"[{iv.low:.3f}, {iv.high:.3f}]"
    return f"{iv.value:>9.3f}  {interval:<22}"
