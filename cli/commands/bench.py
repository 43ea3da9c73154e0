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


class BenchGroup(click.Group):
    """Imports a subcommand's module when the subcommand is asked for (run, or listed by
    ``md bench --help``), not when md starts: they import torch's and trimesh's heavy parts,
    which ``md --help`` need not wait for (1.5 s of its 5 on a 2-core machine)."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted([*super().list_commands(ctx), *(m.rsplit(".", 1)[1] for m in BENCH_MODULES)])

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        for module in BENCH_MODULES:
            if module.rsplit(".", 1)[1] == name:
                return importlib.import_module(module).command
        return super().get_command(ctx, name)


@click.group("bench", cls=BenchGroup)
def command() -> None:
    """Time a stage on this machine and print a table.

    \b
    Example:
      md bench extract --res 32 64 --backend marching-tets marching-tets-warp
    """
