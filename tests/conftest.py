"""Shared fixtures: paths to the real KITTI recording (skips when absent) and a CLI runner."""
from __future__ import annotations

from pathlib import Path

import pytest

# the ray marker and, under CI, a skipped Ray test as a failure (tests/needs_extra.py)
from needs_extra import pytest_collection_modifyitems, pytest_runtest_makereport  # noqa: F401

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
def run_cli(tmp_path, monkeypatch, capsys):
    """Run the modalink CLI in-process as a user would; returns (exit_code, stdout, stderr).

    The workspace defaults to ``tmp_path/ws`` through $MODALINK_WORKSPACE.
    """
    from pipeline.cli import main

    monkeypatch.setenv("MODALINK_WORKSPACE", str(tmp_path / "ws"))

    def _run(*args: str):
        capsys.readouterr()
        code = main([str(a) for a in args])
        out, err = capsys.readouterr()
        return code, out, err

    return _run

