"""Option types shared by several verbs."""

from __future__ import annotations

from pathlib import Path

import click

from mdcore.diffusion.config import MAX_SEED, SampleConfig
from mdcore.errors import MdError
from mdcore.geometry.cleanup import CLEANUPS


class ManyValues(click.Option):
    """An option that takes every following word up to the next option: ``--res 32 64 128``.

    Use with ``multiple=True``; the values arrive as a tuple converted by ``type``.
    """

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("multiple", True)
        super().__init__(*args, **kwargs)

    def add_to_parser(self, parser, ctx) -> None:
        super().add_to_parser(parser, ctx)
        for name in self.opts:
            option = parser._long_opt.get(name) or parser._short_opt.get(name)
            if option is None:
                continue
            previous = option.process

            def process(value, state, previous=previous):
                values = [value]
                while state.rargs and not state.rargs[0].startswith("-"):
                    values.append(state.rargs.pop(0))
                for v in values:
                    previous(v, state)

            option.process = process


#: a sample's seed: sample i of a run draws from seed + i, which torch generators hold in an int64
SEED = click.IntRange(0, MAX_SEED)


#: ``--overwrite`` of the verbs that write a folder of results with a log (md sample, ...)
overwrite_option = click.option(
    "--overwrite",
    is_flag=True,
    help="Write into an --out that holds earlier results (same names are replaced).",
)


def check_out_folder(out: Path, log: str, overwrite: bool) -> None:
    """:raises MdError: ``out`` is a file, or holds earlier results (their ``log``) and
    ``overwrite`` is off: a rerun with other settings would replace some of their files and
    leave the rest beside the new log."""
    if out.exists() and not out.is_dir():
        raise MdError(f"--out {out} is a file; give a folder")
    if not overwrite and (out / log).exists():
        raise MdError(
            f"--out {out} already holds results ({log}); give another --out, or --overwrite "
            "to write over them"
        )


def _to_device(ctx: click.Context, param: click.Parameter, value: str):
    from md_cli.devices import pick_device

    return pick_device(value)


#: ``--device``, the same text in every verb; the command receives a ``torch.device``
device_option = click.option(
    "--device",
    default="auto",
    show_default=True,
    callback=_to_device,
    help="auto (the local CUDA device if there is one, else cpu), cpu, cuda or cuda:N.",
)


def component_option(kind: str, flag: str | None = None, **kwargs):
    """``--<kind>`` naming a registered component; ``auto`` lets the registry pick for the
    device (``mdcore.registry.pick``)."""
    kwargs.setdefault("help", f"a registered {kind} (md plugins lists them), or auto.")
    kwargs.setdefault("default", "auto")
    return click.option(flag or f"--{kind}", show_default=True, **kwargs)


def _to_fit_settings(ctx: click.Context, param: click.Parameter, value: tuple[str, ...]) -> dict:
    from mdcore.fit.config import parse_settings

    return parse_settings(value)


#: ``--set FIELD=VALUE`` of md fit and md bench fit; the command receives FitConfig overrides
fit_settings_option = click.option(
    "--set",
    "settings",
    multiple=True,
    metavar="FIELD=VALUE",
    callback=_to_fit_settings,
    help="Any FitConfig setting, e.g. --set w_normal=2 --set sdf_reg=0.1,0.005 (docs/fitting.md).",
)

#: the options every verb that writes generated meshes shares (md sample, complete, interpolate)
mesh_format_option = click.option(
    "--format",
    "fmt",
    type=click.Choice(["obj", "ply", "glb"]),
    default="obj",
    show_default=True,
)
precision_option = click.option("--precision", type=click.Choice(["fp32", "bf16"]), default="fp32")

#: every sampling default, as SampleConfig holds it
SAMPLING = SampleConfig()


def sampling_options(refine_what: str = "the offsets", defaults: SampleConfig = SAMPLING):
    """``--sampler --steps --eta --batch --refine/--no-refine --cleanup/--raw --smooth
    --guidance``, with ``defaults`` (:class:`SampleConfig`'s own unless a verb has a preset);
    the verb receives them under those names, for :func:`sample_config`."""
    options = [
        component_option("sampler", default=defaults.sampler),
        click.option(
            "--steps",
            default=defaults.steps,
            show_default=True,
            type=int,
            help="Sampler steps of each pass (refinement runs a second pass).",
        ),
        click.option("--eta", type=click.FloatRange(0, 1), help="DDIM noise (0: deterministic)."),
        click.option(
            "--batch",
            default=defaults.batch,
            show_default=True,
            type=int,
            help="Samples per network call (a sample does not depend on it).",
        ),
        click.option(
            "--refine/--no-refine",
            default=defaults.refine,
            show_default=True,
            help=f"Regenerate {refine_what} with the rounded SDFs held fixed.",
        ),
        click.option(
            "--cleanup/--raw",
            default=defaults.cleanup is not None,
            show_default=True,
            help="Remove small parts (and smooth, as --smooth says); --raw: the mesh as extracted.",
        ),
        smooth_option(defaults.cleanup.smoother if defaults.cleanup else "none"),
        click.option(
            "--guidance",
            default=defaults.guidance,
            show_default=True,
            type=click.FloatRange(0),
            help="Classifier-free guidance of --family: 0 the unconditional model, 1 the "
            "family's, more pushes further toward it (twice the network work a step).",
        ),
    ]

    def decorate(command):
        for option in reversed(options):
            command = option(command)
        return command

    return decorate


def smooth_option(default: str):
    """``--smooth NAME``: the smoother of the clean-up (:data:`CLEANUPS`)."""
    return click.option(
        "--smooth",
        type=click.Choice(list(CLEANUPS)),
        default=default,
        show_default=True,
        help="Smoothing after the small parts are removed: none, taubin (lambda 0.5, mu "
        "0.53, 5 iterations; does not shrink) or laplacian (the paper's lambda 0.25, 5 "
        "steps; shrinks). Measured in docs/generation.md.",
    )


def sample_config(
    *,
    sampler: str,
    steps: int,
    eta: float | None,
    batch: int,
    refine: bool,
    cleanup: bool,
    smooth: str,
    guidance: float,
) -> SampleConfig:
    """The SampleConfig of :func:`sampling_options`' values."""
    return SampleConfig(
        sampler=sampler,
        steps=steps,
        options={} if eta is None else {"eta": eta},
        refine=refine,
        cleanup=CLEANUPS[smooth] if cleanup else None,
        batch=batch,
        guidance=guidance,
    )


#: ``--family NAME``: what a verb generates from a model of several families
family_option = click.option(
    "--family",
    help="Generate this family of a model trained on several (md train DATA...; md plugins "
    "and the run's config.json list them). [default: none: the unconditional model]",
)


ema_option = click.option(
    "--ema/--no-ema", default=True, show_default=True, help="EMA or raw weights."
)


#: what md train and md sample say before the first step of a compiled network
COMPILE_NOTE = "torch.compile builds the network in the first steps: minutes, not ms"


def run_or_bundled(run: Path | None, ema: bool) -> Path:
    """RUN, or without one the bundled chair model's run folder (docs/model-card.md).

    :raises MdError: no RUN with ``--no-ema``: the bundled model ships its EMA weights only."""
    if run is not None:
        return run
    if not ema:
        raise MdError("the bundled model ships its EMA weights only; drop --no-ema or give a RUN")
    from md_models import bundled_run

    return bundled_run()


#: ``--out/-o FOLDER`` of a verb that writes a folder of results
out_folder_option = click.option(
    "--out", "-o", required=True, type=click.Path(path_type=Path), help="Output folder."
)


def generating_options(command):
    """``--device --precision --format --ema/--no-ema --overwrite``: what every verb that
    generates shapes from a run takes (md sample, complete, interpolate)."""
    for option in reversed(
        (device_option, precision_option, mesh_format_option, ema_option, overwrite_option)
    ):
        command = option(command)
    return command
