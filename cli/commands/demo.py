"""``md demo``: chairs sampled from the bundled model in a minute or two on a CPU, or the
whole pipeline from scratch (shapes, fit, train, sample, eval).

Both are scripts of md's own verbs, run as the command line runs them, so what the demo
prints is what a user of those verbs sees.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import click

from md_cli.options import SEED, device_option
from mdcore.diffusion.config import SampleConfig

#: how the demo samples: md sample's defaults
DEMO = SampleConfig()
#: --from-scratch holds out this share of its shapes as the test split
SCRATCH_TEST_FRACTION = 0.25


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

    \b
    Example:
      md demo
      md demo --n 4 --steps 50 --out chairs
      md demo --from-scratch --out scratch
      md demo --from-scratch --family mug --shapes 12 --train-steps 200 --out mugs
    """
    began = time.perf_counter()
    if from_scratch:
        from mdcore import registry

        registry.get("grid", "bcc")(resolution=res)  # a bad --res fails before any shape
        scratch = Scratch(family, shapes, res, train_steps)
        _from_scratch(out, count, steps, seed, scratch, device)
    else:
        _md(
            "sample",
            n=count,
            steps=steps,
            seed=seed,
            batch=count,
            device=device,
            out=out,
            overwrite=True,  # make demo twice gives the same files
        )
        click.echo(
            f"demo: {count} chairs from the bundled model in {out}, preview {out}/preview.png"
        )
    click.echo(f"demo done in {time.perf_counter() - began:.0f} s")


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
