"""Shared fixtures: paths to the real KITTI recording (skips when absent) and a CLI runner."""
from __future__ import annotations

from pathlib import Path

import pytest

from needs_extra import in_ci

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


def pytest_collection_modifyitems(items):
    """Tests on the local Ray cluster carry the ``ray`` marker (``-m "not ray"`` leaves them out)."""
    for item in items:
        if "ray_ex" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.ray)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Under CI a skipped Ray test is a failure: CI installs every extra, so nothing may go untested."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and in_ci() and item.get_closest_marker("ray"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"CI runs every Ray test, but this one was skipped: {reason}"
