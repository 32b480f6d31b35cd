"""Optional extras in tests: skip naming the extra to install, except under CI, where every test must run.

The two pytest hooks below are imported by tests/conftest.py.
"""
from __future__ import annotations

import importlib
import os
from types import ModuleType

import pytest


def in_ci() -> bool:
    """True under CI (env CI=true, as GitHub Actions, GitLab and .ci/run set it)."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def require_extra(module: str, extra: str) -> ModuleType:
    """Import ``module`` of the optional ``extra``; skip the test without it (fail it under CI)."""
    try:
        return importlib.import_module(module)
    except ImportError:
        pass
    reason = f'needs the {extra} extra: pip install -e ".[{extra}]"'
    if in_ci():
        pytest.fail(f"CI installs every extra, but {module} is missing: {reason}", pytrace=False)
    pytest.skip(reason)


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
