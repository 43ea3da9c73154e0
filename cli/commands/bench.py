"""``md bench``: speed measurements, one subcommand per stage."""

from __future__ import annotations

import importlib

import click

#: modules whose ``command`` is a ``md bench`` subcommand
BENCH_MODULES: tuple[str, ...] = (
    "md_cli.bench.extract",
    "md_cli.bench.render",
    "md_cli.bench.fit",
    "md_cli.bench.train",
    "md_cli.bench.sample",
    "md_cli.bench.onnx",
)


@click.group("bench")
def command() -> None:
    """Time a stage on this machine and print a table.

    \b
    Example:
      md bench extract --res 32 64 --backend marching-tets marching-tets-warp
    """


for _module in BENCH_MODULES:
    command.add_command(importlib.import_module(_module).command)
