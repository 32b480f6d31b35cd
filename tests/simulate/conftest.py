"""Shared fixtures: town 0 built once per session (building it takes ~1.5 s)."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def town0():
    from stages.simulate.town import build_town

    return build_town(0)
