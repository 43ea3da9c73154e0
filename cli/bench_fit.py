"""(being written)"""

import click


@click.command("fit")
def command() -> None:
    """(being written)"""
    raise click.ClickException("md bench fit is not built yet")
