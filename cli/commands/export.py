"""``md export``: a trained run's denoiser to ONNX, with model.json for the runtime."""

from __future__ import annotations

from pathlib import Path

import click

from md_cli.options import ema_option, run_or_bundled


@click.command("export")
@click.argument("run", required=False, type=click.Path(path_type=Path))
@click.option(
    "--out",
    "--output",
    "-o",
    "output",
    required=True,
    type=click.Path(path_type=Path),
    help="model.onnx",
)
@click.option("--opset", default=18, show_default=True, type=click.IntRange(17, 23))
@ema_option
@click.option("--dtype", type=click.Choice(["fp32", "fp16"]), default="fp32", show_default=True)
def command(run: Path | None, output: Path, opset: int, ema: bool, dtype: str) -> None:
    """Export the denoiser of RUN to ONNX and check it against torch with onnxruntime;
    without RUN, the bundled chair model (docs/model-card.md; md_models holds its export too).

    The graph takes x [B, V, 4] float32 and t [B] int64 and returns eps; B is symbolic.
    model.json beside it holds the grid, schedule and parity figures that the torch-free
    runtime (python -m md_exporters.runtime) needs. An export whose onnxruntime output
    differs from the float32 torch network by more than 1e-4 (fp16: 2e-2) relative is
    refused, and nothing is written. fp16 halves the file of a U-Net but is not faster on
    onnxruntime's CPU; the gnn has no fp16 export (its scatter has no fp16 CPU kernel).

    \b
    Example:
      md export runs/chairs -o chairs.onnx
      python -m md_exporters.runtime chairs.onnx --n 4 --out samples
    """
    from tqdm import tqdm

    from md_exporters.export import EXPORT_STAGES, export_onnx

    run = run_or_bundled(run, ema)

    # on a terminal only (disable=None): a log of the export holds its one line of result;
    # shown after a second, so a RUN that fails to load is its error line alone
    bar = tqdm(total=len(EXPORT_STAGES), desc="export", unit="stage", disable=None, delay=1)
    with bar:

        def on_stage(name: str) -> None:
            bar.update(EXPORT_STAGES.index(name) - bar.n)
            bar.set_postfix_str(name)

        meta, parity = export_onnx(
            run, output, opset=opset, ema=ema, dtype=dtype, on_stage=on_stage
        )
        bar.update(bar.total - bar.n)
    figures = ", ".join(f"batch {p.batch} {p.max_rel_error:.1e}" for p in parity)
    click.echo(f"wrote {output} and {meta.name}; onnxruntime vs torch max rel error: {figures}")
