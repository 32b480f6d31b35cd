"""One real local Ray cluster (2 CPUs, no dashboard) shared by the executor tests, shut down at the end.

Ray is the optional ``ray`` extra: without it these tests skip, naming the extra (under CI they fail).
"""
from __future__ import annotations

import pytest

from needs_extra import require_extra


@pytest.fixture(scope="session")
def ray_ex():
    require_extra("ray", "ray")
    from pipeline.executors import get_executor

    ex = get_executor("ray", workers=2)
    yield ex
    ex.close()
