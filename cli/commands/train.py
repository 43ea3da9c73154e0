"""``md train``: a dataset of grid records in, a checkpointed training run out."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import click
from tqdm import tqdm

from md_cli.options import COMPILE_NOTE, component_option, device_option
from mdcore.diffusion.denoiser import PRECISIONS
from mdcore.train.config import TrainConfig

if TYPE_CHECKING:
    from mdcore.train.logs import LogRow
    from mdcore.train.session import TrainSession

DEFAULTS = TrainConfig()


def _default(name: str) -> str:
    return f"[default: {getattr(DEFAULTS, name)}; --resume: the run's own]"


@contextmanager
def _say_where_it_stopped(is_main: bool) -> Iterator[None]:
    try:
        yield
    except KeyboardInterrupt as exc:
        if exc.args and is_main:
            click.echo(f"md train: {exc.args[0]}; --resume continues the run", err=True)
        raise


class _Progress:
    """What md train prints on the main process: the run it starts or resumes, then a bar
    over the steps (none for a run already at its step count)."""

    def __init__(self, stack: ExitStack) -> None:
        self.stack = stack
        self.bar: tqdm | None = None

    def start(self, session: TrainSession) -> None:
        config, train_config, plan = session.config, session.train_config, session.plan
        steps = train_config.steps
        for damaged in plan.passed:
            click.echo(f"md train: {damaged}; removed", err=True)
        if plan.start is not None:
            click.echo(f"resuming from {plan.start.folder} (step {plan.start.step})")
        families = session.data.families
        if families:
            click.echo(f"families: {', '.join(families)} (labels 0 to {len(families) - 1})")
        click.echo(
            f"training {config.describe()}: {len(session.data)} records, batch "
            f"{train_config.batch} over {session.info.world} process(es), {steps} steps on "
            f"{session.device} -> {session.run}"
        )
        if session.done:
            click.echo(f"{session.run} is already at step {config.step}; pass a larger --steps")
            return
        if train_config.compile:
            click.echo(COMPILE_NOTE)
        bar = tqdm(
            total=steps,
            initial=config.step,
            unit="step",
            desc="train",
            dynamic_ncols=True,
            mininterval=0.5,
        )
        self.bar = self.stack.enter_context(bar)

    def step(self, _done: int) -> None:
        if self.bar is not None:
            self.bar.update()

    def log(self, row: LogRow) -> None:
        self.bar.set_postfix(loss=f"{row.loss:.4f}", samples_s=f"{row.samples_per_s:.1f}")


@click.command("train")
@click.argument("data", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", "-o", required=True, type=click.Path(path_type=Path), help="Run folder.")
@component_option(
    "denoiser", help="a registered denoiser (md plugins lists them), or auto (--resume: the run's)."
)
@click.option(
    "--preset",
    help="Denoiser preset (paper, small, compact, tiny). [default: small; --resume: the run's]",
)
@click.option(
    "--steps", type=click.IntRange(1), help=f"Steps of the whole run. {_default('steps')}"
)
@click.option("--batch", type=click.IntRange(1), help=f"Global batch. {_default('batch')}")
@click.option(
    "--lr",
    type=click.FloatRange(0, 1, min_open=True),
    help=f"Adam learning rate. {_default('lr')}",
)
@click.option("--warmup", type=click.IntRange(0), help=f"Warm-up steps. {_default('warmup')}")
@click.option(
    "--precision",
    type=click.Choice(PRECISIONS),
    help=f"bf16: the network under autocast. {_default('precision')}",
)
@click.option(
    "--compile/--no-compile",
    default=None,
    help=f"Run the network through torch.compile. {_default('compile')}",
)
@click.option("--resume", is_flag=True, help="Continue the run in --out from its checkpoint.")
@device_option
@click.option(
    "--seed", type=click.IntRange(0), help=f"Weights, data order, noise. {_default('seed')}"
)
@click.option(
    "--checkpoint-every",
    type=click.IntRange(1),
    help=f"Steps between checkpoints. {_default('checkpoint_every')}",
)
@click.option(
    "--keep",
    type=click.IntRange(1),
    help=f"Checkpoints kept (the newest); older ones are removed. {_default('keep')}",
)
@click.option(
    "--log-every", type=click.IntRange(1), help=f"Steps per metrics row. {_default('log_every')}"
)
@click.option(
    "--shift",
    type=click.FloatRange(0),
    help=f"Half-width of the random offset shift per sample. {_default('shift')}",
)
@click.option(
    "--ema-decay",
    type=click.FloatRange(0, 1, max_open=True),
    help=f"Long-run decay of the weight average; lower it for short runs. {_default('ema_decay')}",
)
@click.option(
    "--label-dropout",
    type=click.FloatRange(0, 1, max_open=True),
    help="With several DATA folders: the share of samples trained as no family (what "
    f"--guidance needs). {_default('label_dropout')}",
)
@click.option("--tensorboard", is_flag=True, help="Also write TensorBoard events to RUN.")
def command(data, out, denoiser, preset, resume, device, tensorboard, **options) -> None:
    """Train a denoiser on the fitted records in DATA (a folder written by md fit).

    Several DATA folders train one model of several families, each folder a family named by
    the folder (md sample --family NAME); a share of the samples (--label-dropout) is
    trained as no family, so that one network also learns the unconditional prediction
    that classifier-free guidance (md sample --guidance) needs.

    RUN (--out) receives config.json before the first step, then every --checkpoint-every
    steps a checkpoint folder RUN/checkpoints/step-NNNNNNNN (weights, EMA weights, optimiser
    state, its config and a manifest), written whole or not at all; the newest --keep stay.
    metrics.csv gets a row every --log-every steps and loss.png is redrawn at each
    checkpoint. --resume continues exactly where the newest whole checkpoint left off;
    options not given keep the run's values. One md train writes a RUN at a time. Under
    torchrun, every process takes its share of the global --batch.

    \b
    Example:
      md fit chairs --out chair-grids --res 32
      md train chair-grids --out chair-run --preset small --steps 50000 --batch 16
      md train chair-grids --out chair-run --resume --steps 100000
      md train grids/chair grids/table grids/lamp --out furniture --preset compact
      torchrun --nproc_per_node=4 -m md_cli train chair-grids --out run --batch 64
    """
    from mdcore import registry
    from mdcore.folder_lock import hold
    from mdcore.train import distributed
    from mdcore.train.data import GridDataset
    from mdcore.train.run_folder import checkpoint_folder
    from mdcore.train.session import train

    options = {key: value for key, value in options.items() if value is not None}
    dataset = GridDataset.load_families(data)
    if not resume:
        denoiser = registry.pick("denoiser", denoiser, device)
    elif denoiser == "auto":
        denoiser = None  # the run's own
    is_main = distributed.from_env().is_main
    with _say_where_it_stopped(is_main), ExitStack() as stack:
        if is_main:  # the one process that writes RUN
            stack.enter_context(hold(out, "md train"))
        progress = _Progress(stack)
        result = train(
            dataset,
            out,
            denoiser=denoiser,
            preset=preset,
            options=options,
            device=device,
            resume=resume,
            tensorboard=tensorboard,
            on_start=progress.start,
            on_step=progress.step,
            on_log=progress.log,
        )
    if progress.bar is not None:
        click.echo(
            f"step {result.step}: loss {result.loss:.4g}, {result.seconds:.1f} s of training; "
            f"checkpoint in {checkpoint_folder(out, result.step)}"
        )
