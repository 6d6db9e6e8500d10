"""``toothscan config``: the effective settings and where each came from."""

from __future__ import annotations

from typing import TYPE_CHECKING

import click

from toothscan.config import KEYS, user_config_file

if TYPE_CHECKING:
    from toothscan.config import Settings


@click.command()
@click.pass_obj
def config(settings: Settings) -> None:
    """Show the settings toothscan.toml gives and the file of each (options win over them)."""
    for key in KEYS:
        if key in settings.values:
            click.echo(f"{key} = {settings.values[key]}  ({settings.sources[key]})")
        else:
            click.echo(f"{key}: not set")
    read = ", ".join(str(p) for p in settings.files) or "none"
    click.echo(f"files read: {read} (searched: {user_config_file()}, then ./toothscan.toml; "
               "or --config FILE only); options on the command line win")
