"""(being written)"""

import click


@click.command("render")
def command() -> None:
    """(being written)"""
    raise click.ClickException("md bench render is not built yet")
