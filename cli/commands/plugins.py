"""``md plugins``: what is registered, by whom."""

from __future__ import annotations

import json

import click

from mdcore import registry


@click.command("plugins")
@click.option(
    "--json", "as_json", is_flag=True, help="Print {kind: [{name, provider, description}]}."
)
def command(as_json: bool) -> None:
    """List every registered component by kind, with its provider.

    \b
    Example:
      md plugins
      MD_DISABLE_PLUGINS=ddim md plugins --json
    """
    described = registry.default().describe()
    if as_json:
        payload = {kind: [e.as_dict() for e in entries] for kind, entries in described.items()}
        click.echo(json.dumps(payload, indent=2))
        return
    for kind, entries in described.items():
        click.secho(kind, bold=True)
        if not entries:
            click.echo("  (none)")
        width = max((len(e.name) for e in entries), default=0)
        for e in entries:
            click.echo(f"  {e.name:<{width}}  {e.provider:<12}  {e.description}")
