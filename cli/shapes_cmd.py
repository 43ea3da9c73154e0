"""(being written)"""

import click


@click.command("shapes")
def command() -> None:
    """(being written)"""
    raise click.ClickException("md shapes is not built yet")
