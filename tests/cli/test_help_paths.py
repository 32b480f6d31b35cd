"""Every command's --help shows paths a user has: no developer-machine folders."""
from __future__ import annotations

import click
import pytest

from pipeline.cli import COMMANDS, cli


def _helps(ctx: click.Context, cmd: click.Command, path: str):
    yield path, cmd.get_help(ctx)
    if isinstance(cmd, click.Group):
        for name in cmd.list_commands(ctx):
            sub = cmd.get_command(ctx, name)
            yield from _helps(click.Context(sub, info_name=name, parent=ctx), sub, f"{path} {name}")


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help_names_no_developer_paths(name):
    root = click.Context(cli, info_name="modalink")
    cmd = cli.get_command(root, name)
    for path, text in _helps(click.Context(cmd, info_name=name, parent=root), cmd, f"modalink {name}"):
        for bad in ("../shared", "/work/", "kitti-raw-0013"):
            assert bad not in text, f"`{path} --help` mentions {bad}"
