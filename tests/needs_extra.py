"""Optional extras in tests: skip naming the extra to install, except under CI, where every test must run."""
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
