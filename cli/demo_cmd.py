"""(being written)"""

import click


@click.command("demo")
def command() -> None:
    """(being written)"""
    raise click.ClickException("md demo is not built yet")
