"""Tests of an optional extra skip, naming the extra, on a user's machine and fail under CI."""
from __future__ import annotations

import pytest

from needs_extra import require_extra


def test_missing_extra_skips_naming_the_install_command(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match=r'^needs the ray extra: pip install -e "\.\[ray\]"$'):
        require_extra("modalink_no_such_module", "ray")


def test_missing_extra_fails_under_ci(monkeypatch):
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match=r"CI installs every extra, but modalink_no_such_module is missing"):
        require_extra("modalink_no_such_module", "ray")


def test_present_module_is_returned(monkeypatch):
    monkeypatch.setenv("CI", "true")
    assert require_extra("json", "none").dumps([1]) == "[1]"


RAY_TEST_SKIPPED_FOR_ANOTHER_REASON = """
import pytest

@pytest.fixture
def ray_ex():
    pytest.skip("cluster unavailable")

def test_on_ray(ray_ex):
    pass

def test_plain():
    pass
"""


@pytest.mark.parametrize("ci, outcome", [("true", dict(passed=1, errors=1)), ("", dict(passed=1, skipped=1))])
def test_a_skipped_ray_test_fails_only_under_ci(pytester, monkeypatch, ci, outcome):
    monkeypatch.setenv("CI", ci)
    pytester.makeconftest("from needs_extra import pytest_collection_modifyitems, pytest_runtest_makereport\n")
    pytester.makepyfile(test_sub=RAY_TEST_SKIPPED_FOR_ANOTHER_REASON)
    result = pytester.runpytest_inprocess("-p", "no:cacheprovider")
    result.assert_outcomes(**outcome)
    if ci:
        result.stdout.fnmatch_lines(["*CI runs every Ray test, but this one was skipped: Skipped: cluster unavailable*"])
