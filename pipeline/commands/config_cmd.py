"""`modalink config`: print the effective config as TOML."""
from __future__ import annotations

import click

from pipeline.config import config_from_options, config_options, dump_toml


@click.command(name="config")
@config_options
def command(preset: str | None, config_path, overrides: tuple[str, ...]) -> None:
    """Print the effective config (preset + TOML file + --set overrides) as TOML."""
    click.echo(dump_toml(config_from_options(preset, config_path, overrides)), nl=False)
