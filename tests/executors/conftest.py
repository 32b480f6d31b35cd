"""One real local Ray cluster (2 CPUs, no dashboard) shared by the executor tests, shut down at the end."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def ray_ex():
    from pipeline.executors import get_executor

    ex = get_executor("ray", workers=2)
    yield ex
    ex.close()
