"""Atomic writes leave either the old file or the new one, never a partial one."""
from __future__ import annotations

import pytest

from stages.io.atomic import TMP_PREFIX, atomic_path, remove_stale_temps, write_json_atomic


def test_failed_write_leaves_old_content_and_no_temp(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("killed")
    assert target.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [target]


def test_json_is_stable_and_stale_temps_are_cleared(tmp_path):
    write_json_atomic(tmp_path / "a.json", {"b": 1, "a": [1, 2]})
    assert (tmp_path / "a.json").read_text() == '{\n  "a": [\n    1,\n    2\n  ],\n  "b": 1\n}\n'
    (tmp_path / (TMP_PREFIX + "x")).write_text("partial")
    assert remove_stale_temps(tmp_path) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
