"""(being written)"""

import click


@click.command("extract")
def command() -> None:
    """(being written)"""
    raise click.ClickException("md bench extract is not built yet")
