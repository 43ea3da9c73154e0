"""Rank generated meshes from worst to best, the way the model card shows its failures.

Each sample of GEN gets its Chamfer distance (md eval's: normalised shapes, --points points)
to its nearest shape in REF and its validity failures (md eval's checks), and the samples
rank by that distance, farthest first: a sample unlike every reference (a tangle, a blob)
ranks above one that is the object with a floater, which md eval's valid share counts
instead. Prints one line per sample (rank, file, nearest-reference CD x10^3, failures) and,
with --render, writes a contact sheet of the worst --worst samples through md render.

    python tools/benchmarks/worst_samples.py samples chairs-test --worst 8 --render worst.png
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from mdcore.eval.generative import pairwise_chamfer
from mdcore.eval.shapes import find_shapes, load_draws
from mdcore.eval.validity import failures


def ranked(gen: Path, ref: Path, points: int, seed: int) -> list[tuple[Path, float, tuple]]:
    """GEN's samples, farthest from REF first: (path, CD to the nearest reference, failures)."""
    found: dict[Path, tuple] = {}
    paths = find_shapes(gen)
    samples = load_draws(paths, points, [seed], on_mesh=lambda p, m: found.update({p: failures(m)}))
    refs = load_draws(find_shapes(ref), points, [seed])
    nearest = pairwise_chamfer(samples[0], refs[0]).min(dim=1).values
    rows = [(p, float(d), found.get(p, ())) for p, d in zip(paths, nearest, strict=True)]
    return sorted(rows, key=lambda row: -row[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("gen", type=Path)
    parser.add_argument("ref", type=Path)
    parser.add_argument("--points", type=int, default=2048)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--worst", type=int, default=8)
    parser.add_argument("--render", type=Path, help="contact sheet of the worst samples")
    args = parser.parse_args()
    rows = ranked(args.gen, args.ref, args.points, args.seed)
    for rank, (path, distance, failed) in enumerate(rows):
        print(f"{rank:4d} {path.name} {distance * 1e3:8.3f} {','.join(failed) or 'valid'}")
    if args.render:
        worst = [str(path) for path, _, _ in rows[: args.worst]]
        cli = [sys.executable, "-m", "md_cli.main", "render", *worst, "-o", str(args.render)]
        subprocess.run([*cli, "--views", "4", "--size", "160"], check=True)


if __name__ == "__main__":
    main()
