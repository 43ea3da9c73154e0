"""``md demo``: chairs sampled from the bundled model in a minute or two on a CPU (or a row
of each family of a run trained on several), or the whole pipeline from scratch (shapes,
fit, train, sample, eval).

Both are scripts of md's own verbs, run as the command line runs them, so what the demo
prints is what a user of those verbs sees.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from md_cli.commands.sample import LOG as SAMPLE_LOG
from md_cli.commands.sample import PREVIEW_MESHES
from md_cli.options import SEED, device_option
from mdcore.diffusion.config import SampleConfig
from mdcore.errors import MdError

#: how the demo samples: md sample's defaults
DEMO = SampleConfig()
#: --from-scratch holds out this share of its shapes as the test split
SCRATCH_TEST_FRACTION = 0.25
#: the side in pixels of a tile of the families' preview.png (md sample's preview's)
FAMILY_TILE = 160


def _md(verb: str, *args: object, **options: object) -> None:
    """``md VERB ARGS... --OPTION VALUE...`` as the command line runs it (output, progress
    bars and errors alike); an option ``train_steps=5`` is passed as ``--train-steps 5``,
    ``overwrite=True`` as the flag ``--overwrite``."""
    flags = []
    for key, value in options.items():
        flag = f"--{key.replace('_', '-')}"
        flags += [flag] if value is True else [flag, str(value)]
    root = click.get_current_context().find_root().command
    root.main([verb, *map(str, args), *flags], prog_name="md", standalone_mode=False)


@click.command("demo")
@click.option("--out", "-o", default="demo-out", show_default=True, type=click.Path(path_type=Path))
@click.option("--n", "count", default=8, show_default=True, type=click.IntRange(1))
@click.option(
    "--steps",
    default=DEMO.steps,
    show_default=True,
    type=int,
    help="Sampler steps: md sample's default (SampleConfig).",
)
@click.option("--seed", default=0, show_default=True, type=SEED)
@click.option(
    "--run",
    type=click.Path(path_type=Path),
    help="Sample this trained run (a folder md train wrote, or a model.onnx) instead of the "
    "bundled model; one of several families: N of each.",
)
@click.option(
    "--from-scratch",
    is_flag=True,
    help="Make shapes, fit, train, sample and evaluate, all small (about 3 min on 2 cores).",
)
@click.option("--family", default="chair", show_default=True, help="--from-scratch: shapes.")
@click.option(
    "--shapes",
    default=40,
    show_default=True,
    type=click.IntRange(2),
    help="--from-scratch: procedural shapes, a quarter held out.",
)
@click.option("--res", default=16, show_default=True, type=int, help="--from-scratch: grid size R.")
@click.option(
    "--train-steps",
    default=800,
    show_default=True,
    type=click.IntRange(1),
    help="--from-scratch: training steps.",
)
@device_option
def command(
    out: Path,
    count: int,
    steps: int,
    seed: int,
    run: Path | None,
    from_scratch: bool,
    family: str,
    shapes: int,
    res: int,
    train_steps: int,
    device,
) -> None:
    """Sample N chairs from the bundled model (docs/model-card.md) into OUT, about a minute
    on a laptop CPU: meshes, grid records, OUT/samples.jsonl and OUT/preview.png, as md
    sample writes them.

    With --from-scratch, run every stage small instead: procedural shapes (OUT/shapes, a
    quarter held out in OUT/test), grids fitted at --res (OUT/grids), a tiny U-Net
    trained on them (OUT/run), N samples (OUT/samples) and md eval of the samples against
    the held-out shapes.

    With --run, sample that run instead of the bundled model. A run trained on several
    families (md train DATA...) gives N samples of each family, seeds SEED.. alike in
    every family, in OUT/FAMILY as md sample --family writes them, and OUT/preview.png:
    one row per family, its name first, then its first samples.

    \b
    Example:
      md demo
      md demo --n 4 --steps 50 --out chairs
      md demo --run runs/furniture --n 6 --out furniture
      md demo --from-scratch --out scratch
      md demo --from-scratch --family mug --shapes 12 --train-steps 200 --out mugs
    """
    began = time.perf_counter()
    if from_scratch:
        from mdcore import registry

        if run is not None:
            raise MdError("--from-scratch trains its own run; drop --run or --from-scratch")
        registry.get("grid", "bcc")(resolution=res)  # a bad --res fails before any shape
        scratch = Scratch(family, shapes, res, train_steps)
        _from_scratch(out, count, steps, seed, scratch, device)
    else:
        _sample_demo(run, out, count, steps, seed, device)
    click.echo(f"demo done in {time.perf_counter() - began:.0f} s")


def _sample_demo(run: Path | None, out: Path, count: int, steps: int, seed: int, device) -> None:
    """md sample of RUN (None: the bundled model) into OUT; of a run of families, each
    family into OUT/FAMILY, then OUT/preview.png of a row per family."""
    from md_cli.pipelines import open_pipeline
    from mdcore.render.sheets import check_sheet_size

    families = open_pipeline(run, DEMO, device=device).families  # a bad --run fails here
    given = () if run is None else (run,)
    # overwrite: make demo twice gives the same files
    sample = dict(n=count, steps=steps, seed=seed, batch=count, device=device, overwrite=True)
    if not families:
        _md("sample", *given, **sample, out=out)
        what = f"samples of {run}" if run else "chairs from the bundled model"
        click.echo(f"demo: {count} {what} in {out}, preview {out}/preview.png")
        return
    columns = 1 + min(count, PREVIEW_MESHES)  # the name, then the first samples
    check_sheet_size(len(families), columns, FAMILY_TILE)  # before minutes of sampling
    for name in families:
        _md("sample", *given, **sample, family=name, out=out / name)
    _family_sheet(out, families, columns, device)
    click.echo(
        f"demo: {count} of each family ({', '.join(families)}) in {out}/FAMILY, "
        f"a row per family in {out}/preview.png"
    )


def _family_sheet(out: Path, families: tuple[str, ...], columns: int, device) -> None:
    """OUT/preview.png: a row per family of ``columns`` tiles, its name, then one view of
    each of its first samples by index (a column holds one seed; blank where a sample came
    out empty)."""
    import torch

    from md_cli import components
    from mdcore.records.manifest import json_object
    from mdcore.render.png import write_png
    from mdcore.render.sheets import contact_sheet

    renderer = components.renderer("auto", device)
    rows = []
    for name in families:
        text = (out / name / SAMPLE_LOG).read_text(encoding="utf-8").splitlines()
        lines = sorted(filter(None, map(json_object, text)), key=lambda line: line["index"])
        tiles = [torch.from_numpy(_label_tile(name))]
        tiles += [_view(out / name, line["mesh"], renderer) for line in lines[: columns - 1]]
        tiles += [torch.ones_like(tiles[0])] * (columns - len(tiles))
        rows.append(torch.stack(tiles))
    write_png(out / "preview.png", contact_sheet(torch.stack(rows)))


def _view(folder: Path, mesh: str | None, renderer):
    """[FAMILY_TILE, FAMILY_TILE, 3] one shaded view of the sample's ``mesh`` file in
    ``folder``; white for a sample with none (it came out empty)."""
    import torch

    from mdcore.geometry.mesh_io import load_mesh
    from mdcore.render.sheets import shaded_views

    if mesh is None:
        return torch.ones(FAMILY_TILE, FAMILY_TILE, 3)
    shape = load_mesh(folder / mesh, normalize=False)
    return shaded_views(shape, renderer, views=1, size=FAMILY_TILE)[0]


def _label_tile(name: str) -> np.ndarray:
    """[FAMILY_TILE, FAMILY_TILE, 3] float32 in [0, 1]: ``name`` in black on white, centred."""
    from PIL import Image, ImageDraw, ImageFont  # Pillow comes with matplotlib, a dependency

    image = Image.new("RGB", (FAMILY_TILE, FAMILY_TILE), "white")
    draw = ImageDraw.Draw(image)
    size = FAMILY_TILE // 7
    width = draw.textlength(name, font=ImageFont.load_default(size=size))
    if width > FAMILY_TILE - 8:  # a long name shrinks to fit the tile, not cut off
        size = max(6, int(size * (FAMILY_TILE - 8) / width))
    centre = (FAMILY_TILE / 2, FAMILY_TILE / 2)
    draw.text(centre, name, fill="black", font=ImageFont.load_default(size=size), anchor="mm")
    return np.asarray(image, dtype=np.float32) / 255


@dataclass(frozen=True)
class Scratch:
    """What --from-scratch makes: ``shapes`` of ``family`` at grid size ``res``, trained for
    ``train_steps``."""

    family: str
    shapes: int
    res: int
    train_steps: int


def _from_scratch(out: Path, count: int, steps: int, seed: int, s: Scratch, device) -> None:
    shapes = dict(family=s.family, n=s.shapes, seed=seed, test_fraction=SCRATCH_TEST_FRACTION)
    click.echo("== 1/5 shapes")
    _md("shapes", **shapes, split="train", out=out / "shapes")
    _md("shapes", **shapes, split="test", out=out / "test")
    click.echo("== 2/5 fit")
    try:
        _md(
            "fit",
            out / "shapes",
            out=out / "grids",
            res=s.res,
            preset="fast",
            batch=8,
            device=device,
        )
    except SystemExit as exc:  # md fit exits 1 when a shape failed; the others carry on
        if exc.code != 1:
            raise
        click.echo("demo: going on with the shapes that fitted")
    click.echo("== 3/5 train")
    _md(
        "train",
        out / "grids",
        out=out / "run",
        denoiser="unet3d",
        preset="tiny",
        steps=s.train_steps,
        batch=8,
        lr=1e-3,
        warmup=100,
        ema_decay=0.995,
        checkpoint_every=s.train_steps,
        seed=seed,
        device=device,
    )
    click.echo("== 4/5 sample")
    _md(
        "sample",
        out / "run",
        n=count,
        steps=steps,
        seed=seed,
        batch=count,
        device=device,
        out=out / "samples",
        overwrite=True,
    )
    click.echo(f"== 5/5 eval: samples against the held-out {s.family}s")
    _md("eval", out / "samples", out / "test", points=512, emd="exact", device=device)
