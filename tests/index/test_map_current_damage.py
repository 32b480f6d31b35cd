"""A map's CURRENT or version manifest holding bytes that are not text, garbage or a lost version: one line
naming the file (exit 2) that says how to repair it, and that repair (`build-map --drives ... --rebuild`) works."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from index.map_fixtures import workspace_of_drives  # noqa: E402

BINARY = bytes(range(128, 228))  # not UTF-8, not ASCII


@pytest.fixture
def ws(tmp_path, run_cli) -> Path:
    """tmp_path/ws (run_cli's workspace): drive d, model m0 and map a v0001."""
    root = workspace_of_drives(tmp_path / "ws", {"d": list(range(4))})
    code, _, err = run_cli("build-map", "--model", "m0", "--name", "a", "--drives", "d")
    assert code == 0, err
    return root


@pytest.mark.parametrize("content, why", [
    (BINARY, "not a version name (100 bytes that are not text)"),
    (b"garbage\n", "'garbage' is not a map version (expected vNNNN, e.g. v0001)"),
    (b"v0009\n", "names v0009, which is not a complete version"),
], ids=["not-text", "garbage", "lost-version"])
def test_a_damaged_current_is_one_line_and_rebuild_repairs_it(run_cli, ws, content, why):
    current = ws / "maps" / "a" / "CURRENT"
    current.write_bytes(content)
    line = f"modalink: error: {current}: {why}; rebuild the map: `modalink build-map --name a --drives d --rebuild`\n"
    for args in (("maps", "show", "a"), ("build-map", "--model", "m0", "--name", "a", "--drives", "d")):
        code, _, err = run_cli(*args)
        assert (code, err) == (2, line)
    code, out, err = run_cli("maps", "list")  # the versions are still listed, the broken CURRENT named once
    assert code == 0 and err.count("\n") == 1 and why in err and "v0001" in out
    code, _, err = run_cli("build-map", "--model", "m0", "--name", "a", "--drives", "d", "--rebuild")
    assert code == 0, err
    assert current.read_text() == "v0002\n"
    code, out, err = run_cli("maps", "show", "a", "--json")
    assert code == 0 and '"parent_version": null' in out, err


def test_a_version_manifest_that_is_not_text_is_one_line(run_cli, ws):
    manifest = ws / "maps" / "a" / "v0001" / "manifest.json"
    manifest.write_bytes(BINARY)
    code, _, err = run_cli("maps", "show", "a")
    assert code == 2 and err.count("\n") == 1
    assert err.startswith(f"modalink: error: {manifest}: not valid JSON (") and err.endswith("the map is corrupt, rebuild it\n")
    code, out, err = run_cli("maps", "list")
    assert code == 0 and "broken" in out, err


@pytest.mark.parametrize("edit, why", [
    (lambda m: m.update(version=1), "version is int, not text"),
    (lambda m: m["index"].update(input_dim=7, dim=7), "index input_dim 7 is not descriptor_dim"),
    (lambda m: m.update(keyframe_count="8"), "keyframe_count '8' is not a whole number >= 0"),
    (lambda m: m.update(view_yaws_deg=[0, "180"]), "view_yaws_deg [0, '180'] is not a list of angles"),
    (lambda m: m.update(georef={"georeferenced": True, "origin_lat_deg": float("nan"), "yaw_deg": 0.0}),
     "georef origin_lat_deg nan is not a finite number"),
    (lambda m: m.update(georef={"georeferenced": True, "origin_lat_deg": 49.0, "yaw_deg": "x"}),
     "georef yaw_deg 'x' is not a finite number"),
], ids=["version", "dim", "count", "yaws", "lat", "yaw"])
def test_an_unsealed_manifest_with_a_value_of_the_wrong_type_is_one_line(run_cli, ws, edit, why):
    import json

    manifest = ws / "maps" / "a" / "v0001" / "manifest.json"
    m = json.loads(manifest.read_text())
    m.pop("content_sha256")
    m["schema_version"] = "3.1"  # a manifest from before the seal: read without one
    edit(m)
    manifest.write_text(json.dumps(m))
    code, _, err = run_cli("maps", "show", "a")
    assert code == 2 and err.count("\n") == 1 and err.startswith(f"modalink: error: {manifest}: {why}"), err
    assert err.endswith("; the manifest is damaged, rebuild the map with `modalink build-map --rebuild`\n"), err
