"""(being written)"""

import click


@click.command("render")
def command() -> None:
    """(being written)"""
    raise click.ClickException("md render is not built yet")
