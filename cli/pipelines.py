"""What the verbs that generate share: the pipeline they sample with (a run folder's network,
an ONNX export run by the torch-free runtime, or, given neither, the bundled chair model) and
what they say when Ctrl-C stops them."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import click

from md_cli.options import run_or_bundled
from mdcore.diffusion.config import SampleConfig
from mdcore.diffusion.pipeline import Pipeline
from mdcore.errors import MdError


def open_pipeline(
    run: Path | None,
    config: SampleConfig,
    *,
    device,
    precision: str = "fp32",
    compile: bool = False,
    ema: bool = True,
) -> Pipeline:
    """The pipeline of RUN (a folder md train wrote, or a model.onnx md export wrote; None:
    the bundled model) with ``config``.

    :raises MdError: an export asked for what its export fixed (precision, raw weights) or
        for torch.compile, which onnxruntime does not run."""
    run = run_or_bundled(run, ema)
    if run.suffix == ".onnx":
        if precision != "fp32" or not ema or compile:
            raise MdError(
                f"{run} is an ONNX export, whose weights and precision md export fixed and "
                "which onnxruntime runs; drop --precision, --no-ema and --compile, or sample "
                "the run folder"
            )
        from md_exporters.runtime import OnnxModel

        return OnnxModel.load(run).pipeline(config)
    from mdcore.diffusion.torch_pipeline import from_run

    return from_run(run, config, device=device, precision=precision, compile=compile, ema=ema)


@contextmanager
def say_how_many_are_whole(verb: str, written, total: int, out: Path, rest: str) -> Iterator[None]:
    """On Ctrl-C in the block, say how many of the ``total`` shapes ``written`` (a
    :class:`~mdcore.records.sample_set.SampleSet`) holds whole, and how to make the ``rest``."""
    try:
        yield
    except KeyboardInterrupt:
        whole = len(written.earlier) + written.written
        click.echo(f"{verb}: interrupted; {whole} of {total} are whole in {out}; {rest}", err=True)
        raise
