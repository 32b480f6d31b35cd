"""`modalink maps list|show|diff|prune|verify`: the workspace's versioned maps."""
from __future__ import annotations

import json

import click

from pipeline.config import workspace_option
from pipeline.workspace import Workspace, foreign_map_note


@click.group(name="maps")
def command() -> None:
    """List, show, compare, prune and verify versioned maps."""


@command.command(name="list")
@workspace_option
@click.pass_obj
def list_cmd(ui, workspace) -> None:
    """One row per map version (CURRENT marked with *)."""
    from schemas.errors import ModalinkError
    from stages.index.store import current_version, list_versions, read_manifest

    ws = Workspace.resolve(workspace)
    rows = []
    for name in ws.map_names():
        d = ws.map_dir(name)
        try:
            cur = current_version(d)
        except ModalinkError as exc:  # a broken CURRENT: list the versions anyway, say so once
            cur = None
            ui.warn(f"map {name}: {exc}")
        for ver in list_versions(d):
            try:
                m = read_manifest(d / ver)
            except ModalinkError as exc:  # one broken version must not hide the others
                rows.append([name, ver + (" *" if ver == cur else ""), "broken", "", "", "", str(exc), ""])
                continue
            rows.append([name, ver + (" *" if ver == cur else ""), m.keyframe_count, m.descriptor_dim,
                         m.index.get("factory", m.index.get("kind", "")), m.model_name, ",".join(m.drives), m.created_utc])
    if not rows:
        ui.info(f"no maps in {ws.maps_dir}; build one with `modalink build-map`")
        return
    ui.table(["map", "version", "keyframes", "dim", "index", "model", "drives", "created"], rows)


@command.command(name="show")
@workspace_option
@click.argument("ref", metavar="NAME[@vNNNN]")
@click.option("--json", "as_json", is_flag=True, help="Print the whole manifest as JSON.")
@click.pass_obj
def show_cmd(ui, workspace, ref: str, as_json: bool) -> None:
    """A map version's manifest (default version: CURRENT)."""
    from stages.index.store import resolve

    ws = Workspace.resolve(workspace)
    folder, m = resolve(ws.maps_dir, ref)
    if (note := foreign_map_note(folder, m.name)) is not None:
        ui.warn(note)
    if as_json:
        click.echo(json.dumps(m.to_dict(), indent=2, sort_keys=True))
        return
    rows = [
        ["map", f"{m.name} {m.version}"], ["folder", str(folder)], ["created", m.created_utc],
        ["keyframes", m.keyframe_count], ["drives", ", ".join(m.drives)], ["world frame", m.world_frame],
        ["model", f"{m.model_name} (sha256 {m.model_checksum[:16]}, preset {m.preset or '?'})"],
        ["descriptor dim", m.descriptor_dim], ["index", m.index.get("factory", m.index.get("kind"))],
        ["fingerprint", m.fingerprint[:16]],
        ["georeference", georef_line(m.georef)],
    ]
    rows.append(["built from", m.parent_version or "-"])
    if m.index.get("kind") == "compact":
        rows.append(["index trained by", f"{m.index_trained_by or m.version} ({m.index_trained_keyframes or m.keyframe_count} rows)"])
    ui.table(["field", "value"], rows)
    from stages.index.housekeeping import drive_rows, stamp_utc

    ui.table(["drive", "keyframes", "rows", "recorded from (UTC)", "to", "encoded in"],
             [[r.drive, r.keyframes, r.rows, stamp_utc(r.first_stamp_ns), stamp_utc(r.last_stamp_ns),
               f"{r.added_version} {r.added_utc}".strip() or "?"] for r in drive_rows(folder, m)])


def georef_line(georef: dict) -> str:
    """One line on where the map frame sits on WGS84 (or why it does not know)."""
    from stages.index.georef import Georef

    g = Georef.from_dict(georef)
    if g is None:
        why = (georef or {}).get("reason") or "the map predates georeferencing (map contract < 2.1)"
        return f"none ({why}); localize --prior gnss is not available"
    return (f"{g.datum} ENU origin {g.origin_lat_deg:.7f}, {g.origin_lon_deg:.7f}, {g.origin_alt_m:.1f} m; "
            f"map yaw {g.yaw_deg:.2f} deg, offset {g.t_enu_map_m[0]:.2f}, {g.t_enu_map_m[1]:.2f}, {g.t_enu_map_m[2]:.2f} m; "
            f"fit RMS {g.rms_m:.2f} m (max {g.max_m:.2f} m) over {g.fixes} fixes"
            + (f", {g.outliers} outlier(s) left out" if g.outliers else ""))


@command.command(name="diff")
@workspace_option
@click.argument("ref_a", metavar="NAME@vA")
@click.argument("ref_b", metavar="NAME@vB")
@click.pass_obj
def diff_cmd(ui, workspace, ref_a: str, ref_b: str) -> None:
    """What changed between two versions: drives and keyframes added / removed, model, index."""
    from stages.index.housekeeping import diff_versions
    from stages.index.store import resolve

    ws = Workspace.resolve(workspace)
    (dir_a, a), (dir_b, b) = resolve(ws.maps_dir, ref_a), resolve(ws.maps_dir, ref_b)
    d = diff_versions(dir_a, a, dir_b, b)
    ui.table(["", f"{a.name}@{d.a}", f"{b.name}@{d.b}"], [
        ["rows (keyframe views)", d.rows_a, d.rows_b],
        ["drives added", "", ", ".join(d.drives_added) or "-"],
        ["drives removed", "", ", ".join(d.drives_removed) or "-"],
        ["drives re-encoded", "", ", ".join(d.drives_changed) or "-"],
        ["rows added / removed", "", f"+{d.keyframes_added} / -{d.keyframes_removed}"],
        ["model", d.model["a"], d.model["b"] + ("" if d.model["same"] else "  (changed)")],
        ["index", d.index["a"] + (f" (trained by {d.index['trained_by_a']})" if d.index["trained_by_a"] else ""),
         d.index["b"] + (f" (trained by {d.index['trained_by_b']})" if d.index["trained_by_b"] else "")
         + ("  (retrained)" if d.index["retrained"] else "")],
    ])


@command.command(name="prune")
@workspace_option
@click.argument("name", metavar="NAME")
@click.option("--keep", type=int, required=True, help="Newest versions to keep (CURRENT's and versions in use are always kept).")
@click.option("--dry-run", is_flag=True, help="Only say what would be removed.")
@click.pass_obj
def prune_cmd(ui, workspace, name: str, keep: int, dry_run: bool) -> None:
    """Remove old versions of map NAME, never CURRENT's nor one a running localize has open."""
    from schemas.errors import WorkspaceError
    from stages.index.housekeeping import prune_versions

    ws = Workspace.resolve(workspace)
    if name not in ws.map_names():
        raise WorkspaceError(f"no map named {name!r} in {ws.maps_dir} (have: {', '.join(ws.map_names()) or 'none'}); see `modalink maps list`")
    r = prune_versions(ws.map_dir(name), keep, dry_run=dry_run)
    verb = "would remove" if dry_run else "removed"
    removed = [f"{v} (damaged)" if v in r.damaged else v for v in r.removed]
    ui.info(f"map {name}: {verb} {', '.join(removed) or 'nothing'}; CURRENT {r.kept_current}"
            + (f"; kept in use: {', '.join(r.kept_in_use)}" if r.kept_in_use else ""))


@command.command(name="verify")
@workspace_option
@click.argument("ref", metavar="NAME[@vNNNN]")
@click.pass_obj
def verify_cmd(ui, workspace, ref: str) -> None:
    """Check every file of a map version (default: CURRENT) against its manifest's sha256, and open it."""
    from stages.index.layout import verify_files
    from stages.index.loaded import open_map
    from stages.index.store import resolve

    ws = Workspace.resolve(workspace)
    folder, m = resolve(ws.maps_dir, ref)
    checked = verify_files(folder, m)
    lm = open_map(folder, verify=False)  # rows and index agree with the manifest's counts
    ui.info(f"map {m.name} {m.version}: {checked} files match the manifest's sha256; {lm.index.ntotal} rows of "
            f"{len(m.drives)} drive(s) indexed ({m.index.get('factory', m.index.get('kind'))})")
