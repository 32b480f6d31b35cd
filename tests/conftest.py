"""Shared fixtures: paths to the real KITTI recording (skips when absent) and a CLI runner."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
KITTI_ROOT = REPO.parent / "shared" / "data" / "kitti-raw-0013"
KITTI_DRIVE = KITTI_ROOT / "2011_09_26" / "2011_09_26_drive_0013_sync"


@pytest.fixture
def kitti_drive() -> Path:
    """The real KITTI raw drive 0013 folder; the test skips where ../shared is absent (a user's clone)."""
    if not KITTI_DRIVE.is_dir():
        pytest.skip("real KITTI data not present (../shared/data/kitti-raw-0013)")
    return KITTI_DRIVE


@pytest.fixture
def run_cli(tmp_path, monkeypatch):
    """Run the modalink CLI in-process; returns (exit_code, stdout, stderr)."""
    from click.testing import CliRunner

    from pipeline import cli as cli_module

    monkeypatch.setenv("MODALINK_WORKSPACE", str(tmp_path / "ws"))

    def _run(*args: str):
        runner = CliRunner()
        import sys

        result = {}

        def invoke():
            result["code"] = cli_module.main(list(args))

        out = runner.invoke(_wrap(invoke), [], catch_exceptions=False)
        return result.get("code", out.exit_code), out.stdout, out.stderr

    return _run


def _wrap(fn):
    import click

    @click.command()
    def _c():
        fn()

    return _c
