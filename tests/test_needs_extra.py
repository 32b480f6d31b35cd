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
