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


def test_published_files_and_versions_have_the_modes_of_plain_writes(tmp_path):
    # mkstemp / mkdtemp make 0600 files and 0700 folders; a rename would carry that onto poses.parquet, a
    # model, a map version (unreadable to the group, a web server, a Ray worker under another user)
    import os
    import subprocess
    import sys

    code = (
        "import os, sys\n"
        "os.umask(0o027)\n"
        "from pathlib import Path\n"
        "from stages.io.atomic import write_json_atomic\n"
        "from stages.index.store import publish_version\n"
        "out = Path(sys.argv[1])\n"
        "write_json_atomic(out / 'a.json', {})\n"
        "publish_version(out / 'maps' / 'k', 'fp', lambda tmp, v: (tmp / 'manifest.json').write_text('{}'), parent=None)\n"
        "print(oct(os.stat(out / 'a.json').st_mode & 0o777), oct(os.stat(out / 'maps' / 'k' / 'v0001').st_mode & 0o777),"
        " oct(os.stat(out / 'maps' / 'k' / 'CURRENT').st_mode & 0o777))\n")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    got = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, cwd=root,
                         timeout=120)
    assert got.stdout.split() == ["0o640", "0o750", "0o640"], got.stderr
