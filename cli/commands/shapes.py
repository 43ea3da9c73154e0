"""``md shapes``: write a folder of procedural meshes of one family, with their parameters."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click
import numpy as np

from mdcore import registry
from mdcore.atomic import atomic_write_text, ensure_folder
from mdcore.errors import MdError
from mdcore.geometry.procedural import make_instance, split_for
from mdcore.records.manifest import json_object

FORMATS = ("obj", "ply", "glb")


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def _other_entries(params: Path) -> list[dict]:
    """The lines of an existing params.jsonl, so a second family written into the same
    folder adds to it (the caller drops those of the files it rewrites).

    :raises MdError: the file is not JSON lines."""
    if not params.is_file():
        return []
    entries = []
    for number, line in enumerate(params.read_text(errors="replace").splitlines(), 1):
        entry = json_object(line)
        if entry is None or not isinstance(entry.get("file"), str):
            raise MdError(
                f"{params} line {number} is not a params.jsonl entry; move the file away or "
                "give another --out"
            )
        entries.append(entry)
    return entries


def _family(family: str):
    """The registered shape family ``family``."""
    known = registry.names("shape")
    if family not in known:
        raise MdError(
            f"unknown shape family {family!r}; known families: {', '.join(known) or '(none)'}"
        )
    return registry.get("shape", family)


@click.command("shapes")
@click.option(
    "--family", required=True, help="Shape family: any registered shape (see `md plugins`)."
)
@click.option(
    "--n",
    "count",
    type=click.IntRange(1, 1_000_000),
    default=100,
    show_default=True,
    help="Number of meshes.",
)
@click.option(
    "--seed",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Dataset seed; instance i depends only on (seed, family, i).",
)
@click.option(
    "--out",
    "-o",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Output folder (created).",
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(FORMATS),
    default="obj",
    show_default=True,
    help="Mesh file format.",
)
@click.option(
    "--test-fraction",
    type=click.FloatRange(0.0, 1.0),
    default=0.1,
    show_default=True,
    help="Expected share of instances marked split=test in params.jsonl.",
)
@click.option(
    "--split",
    "only",
    type=click.Choice(("all", "train", "test")),
    default="all",
    show_default=True,
    help="Write only the instances of this split (indices and files keep their numbers).",
)
def command(
    family: str, count: int, seed: int, out: Path, fmt: str, test_fraction: float, only: str
) -> None:
    """Write --n procedural meshes of one --family into --out, with params.jsonl.

    Files are <out>/<family>_<index:04d>.<format>, Y-up, normalised into [-0.45, 0.45]^3.
    Each line of <out>/params.jsonl holds file, family, index, seed, split ("train" or
    "test") and the instance's parameters; the lines of other files already in it are kept,
    so families can share a folder. The same seed gives the same bytes, and --n 10 and
    --n 100 share their first 10 meshes and splits.

    \b
    Example:
      md shapes --family chair --n 100 --seed 0 --out data/chairs
      md shapes --family mug --n 20 --format ply --test-fraction 0.2 --out data/mugs
      md shapes --family chair --n 500 --split train --out data/chairs-train
    """
    from tqdm import tqdm

    from mdcore.geometry.mesh_io import save_mesh

    make = _family(family)
    ensure_folder(out)
    earlier = _other_entries(out / "params.jsonl")
    lines, files = [], []
    tests = 0
    for index in tqdm(range(count), desc=f"md shapes {family}", unit="shape", file=sys.stderr):
        split = split_for(seed, index, test_fraction)
        if only not in ("all", split):
            continue
        mesh, params = make_instance(family, make, seed, index)
        name = f"{family}_{index:04d}.{fmt}"
        save_mesh(mesh, out / name)
        files.append(name)
        tests += split == "test"
        record = {
            "file": name,
            "family": family,
            "index": index,
            "seed": seed,
            "split": split,
            "params": params,
        }
        try:
            lines.append(json.dumps(record, default=_jsonable, sort_keys=False))
        except TypeError as exc:
            raise MdError(
                f"shape family {family!r} returned params that are not JSON: {exc}"
            ) from None
    if not lines:
        raise MdError(f"none of the {count} instances is in split {only!r}; raise --n")
    written = set(files)
    kept = [json.dumps(entry) for entry in earlier if entry["file"] not in written]
    atomic_write_text(out / "params.jsonl", "\n".join(kept + lines) + "\n")
    click.echo(
        f"wrote {len(lines)} {family} meshes ({len(lines) - tests} train, {tests} test) and "
        f"params.jsonl to {out}"
    )
