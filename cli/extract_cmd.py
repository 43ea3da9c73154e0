"""(being written)"""

import click


@click.command("extract")
def command() -> None:
    """(being written)"""
    raise click.ClickException("md extract is not built yet")
