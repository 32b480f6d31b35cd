"""`modalink build-map`: encode the workspace's keyframe depth images into a new versioned map."""
from __future__ import annotations

from pathlib import Path

import click

from pipeline.config import config_from_options, config_options, workspace_option
from pipeline.executors.cli_options import executor_options
from pipeline.workspace import Workspace, check_name
from schemas.errors import InputError, WorkspaceError


def resolve_model(ws: Workspace, given: str | None) -> tuple[Path, str]:
    """(checkpoint path, model name) of ``--model NAME|FILE`` (default: the workspace's newest model)."""
    from stages.encoder.api import model_name_of

    if given:
        p = Path(given).expanduser()
        if p.is_file():
            return p.resolve(), model_name_of(p)
        if "/" in given or "\\" in given or p.suffix == ".pt":  # a path, not a model name
            raise InputError(f"{given}: model file not found; give an existing model.pt or a model name "
                             f"(have: {', '.join(ws.model_names()) or 'none'})")
        path = ws.model_dir(check_name(given, "model")) / "model.pt"
        if not path.is_file():
            have = ", ".join(ws.model_names()) or "none"
            raise WorkspaceError(f"no model {given!r} in {ws.models_dir} (have: {have}) and no such file; train one with `modalink train`")
        return path, given
    names = ws.model_names()
    if not names:
        raise WorkspaceError(f"no trained model in {ws.models_dir}; run `modalink train` first or pass --model FILE")
    return ws.model_dir(names[0]) / "model.pt", names[0]


@click.command(name="build-map")
@workspace_option
@click.option("--drives", "drives", multiple=True, metavar="ID", help="Drives to map (repeatable; default: all ingested).")
@click.option("--model", "model", default=None, metavar="NAME|FILE", help="Model name in the workspace or a model.pt (default: newest).")
@click.option("--name", "map_name", default="default", show_default=True, help="Map name.")
@click.option("--index", "index_kind", type=click.Choice(["flat", "compact"]), default=None,
              help="flat: exact inner product; compact: PCA-reduced + IVF/PQ as size demands (default: config map.index).")
@click.option("--no-verify", "no_verify", is_flag=True,
              help="Check shard parts' names, row counts and sizes only, not their sha256 (huge shard sets), and "
                   "use CURRENT's files without hashing them.")
@click.option("--add-drives", "add_drives", multiple=True, metavar="ID[,ID]", help="Next version = CURRENT's drives plus these.")
@click.option("--remove-drives", "remove_drives", multiple=True, metavar="ID[,ID]", help="Next version = CURRENT's drives minus these.")
@click.option("--rebuild", is_flag=True, help="Encode every drive again (no rows copied from CURRENT) and publish a new version.")
@click.option("--retrain-index", is_flag=True, help="Train the compact index's PCA / IVF afresh instead of keeping CURRENT's.")
@executor_options
@config_options
@click.pass_obj
def command(ui, workspace, drives, model, map_name, index_kind, no_verify, add_drives, remove_drives, rebuild, retrain_index,
            executor, ray_address, workers, preset, config_path, overrides) -> None:
    """Publish maps/NAME/vNNNN: rows of drives unchanged since CURRENT are copied, others encoded (a no-op for the same inputs)."""
    from pipeline.executors.encode_tasks import executor_encoder
    from stages.index.build import build_map

    cfg = config_from_options(preset, config_path, overrides)
    ws = Workspace.resolve(workspace)
    check_name(map_name, "map")
    from pipeline.map_inputs import describe_result, map_inputs, open_input_sets

    inputs = map_inputs(ws, map_name, drives, add_drives, remove_drives, model, index_kind, rebuild, retrain_index)
    model_path, model_name = resolve_model(ws, inputs.model)
    sets = open_input_sets(ws, inputs, model_path, not no_verify, rebuild)
    for w in (w for s in sets for w in s.warnings):
        ui.warn(w)
    # --executor: each batch runs whole on one pool worker or Ray actor (same batches: same bytes).
    encoder, _ = click.get_current_context().with_resource(executor_encoder(model_path, executor, ray_address, workers))
    from stages.index.build import shard_rows

    total = sum(shard_rows(s.parts) for s in sets)
    kind = inputs.index_kind or cfg.map.index
    from dataclasses import asdict

    views = cfg.map.view_yaws_deg
    with ui.progress(total * len(views), f"encode {total} keyframes x {len(views)} views", unit="view") as update:
        result = build_map(sets, encoder, ws.map_dir(map_name), map_name=map_name, model_name=model_name,
                           index_kind=kind, compact_dim=cfg.map.compact_dim, batch_size=cfg.map.batch_size,
                           fov=asdict(cfg.fov), on_progress=update, view_yaws_deg=views,
                           view_jitter_deg=cfg.map.view_jitter_deg,
                           view_empty_warn_excess=cfg.map.view_empty_warn_excess, rebuild=rebuild,
                           retrain_index=retrain_index, parent_version=inputs.base_name,
                           verify_reused=not no_verify)
    for line in result.warnings:
        ui.warn(line)
    if not result.created and not result.switched:
        ui.info(f"map {map_name} {result.version} is up to date")
    elif not result.created:
        ui.info(f"map {map_name}: CURRENT switched to {result.version} (same inputs)")
    else:
        ui.info(f"map {map_name} {result.version}: {total} keyframes x {len(views)} view{'s' if len(views) != 1 else ''} "
                f"({', '.join(f'{y:g}' for y in views)} deg) from {len(sets)} drive(s), "
                f"{kind} index, model {model_name} -> {ws.map_dir(map_name) / result.version}")
        ui.info(f"map {map_name} {result.version}: {describe_result(ws.map_dir(map_name), result.version)}")
