"""`modalink train`: train the ModaLink encoder on the workspace's keyframe shards."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import click

from pipeline.config import config_from_options, config_options, workspace_option
from pipeline.workspace import Workspace, check_name
from schemas.errors import ConfigError, WorkspaceError


@click.command(name="train")
@workspace_option
@click.option("--drives", "drives", multiple=True, metavar="ID", help="Drives to train on (repeatable or comma-separated; default: all).")
@click.option("--name", "name", default=None, help="Model name: written to <workspace>/models/NAME/ (default: the preset name).")
@click.option("--out", "out_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the checkpoint to this file instead (manifest.json beside it).")
@click.option("--epochs", type=int, default=None, help="Total epochs (default: config train.epochs).")
@click.option("--resume", is_flag=True, help="Continue from the checkpoint at the output path.")
@click.option("--backbone-weights", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="torchvision resnet34 ImageNet state_dict file for the trunk (paper preset; layer4/fc ignored).")
@click.option("--max-minutes", type=float, default=None, help="Stop after this much training time (default: config train.max_minutes).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None, help="Default: config train.device (auto).")
@click.option("--no-verify", "no_verify", is_flag=True,
              help="Check shard parts' names, row counts and sizes only, not their sha256 (huge shard sets).")
@config_options
@click.pass_obj
def command(ui, workspace, drives, name, out_path, epochs, resume, backbone_weights, max_minutes, device,
            no_verify, preset, config_path, overrides) -> None:
    """Train the encoder (lazy triplet loss, hard-negative mining); checkpoint + validation every epoch."""
    cfg = config_from_options(preset, config_path, overrides)
    given = {k: v for k, v in {"epochs": epochs, "max_minutes": max_minutes, "device": device}.items() if v is not None}
    if given:
        cfg = replace(cfg, train=replace(cfg.train, **given))
    if name and out_path:
        raise ConfigError("give either --name or --out, not both")
    ws = Workspace.resolve(workspace)
    wanted = [d for item in drives for d in item.split(",") if d]
    drive_ids = ws.require_drives(wanted)
    if out_path is None:
        out_path = ws.model_dir(check_name(name or cfg.preset, "model")) / "model.pt"
    out_path = Path(out_path).expanduser().resolve()
    if out_path.exists() and not resume:
        raise WorkspaceError(f"{out_path} exists; pass --resume to continue training it, or --name/--out for a new model")
    from stages.training.api import TrainPaths, train

    total_epochs = cfg.train.epochs
    last = {"recall": float("nan")}
    bar = {}

    def on_start(s) -> None:
        for w in s.warnings:
            ui.warn(w)
        ui.info(f"training {cfg.preset} on {len(drive_ids)} drive(s): {s.train_keyframes} train / "
                f"{s.val_keyframes} validation keyframes, device {s.device}" + (f" ({s.compute})" if s.compute else "")
                + (f", resuming at epoch {s.resumed_at_epoch}" if s.resumed_at_epoch is not None else ""))
        bar["cm"] = ui.progress(s.steps, "train", unit="step")
        bar["update"] = bar["cm"].__enter__()

    def on_step(s: dict) -> None:
        if s.get("event") == "warmup_done":
            ui.detail(f"step {s['step']}: trunk warm-up done; NMF and NetVLADs re-initialised on it ({s['init']})")
            return
        if s["loss"] == s["loss"]:  # the progress bar is the only per-step output
            bar["update"](1, epoch=s["epoch"] + 1, loss=s["loss"], recall=last["recall"], img_s=s["images_per_s"])

    def on_epoch(e: dict) -> None:
        if e["recall_at_1"] == e["recall_at_1"]:  # not validated this epoch (warm-up, val_every_epochs): keep the last
            last["recall"] = e["recall_at_1"]
        ui.detail(f"epoch {e['epoch']}/{total_epochs}: loss {e['loss']:.4f}, recall@1 {e['recall_at_1']:.3f}, "
                  f"{e['images_per_s']:.1f} images/s")

    paths = TrainPaths(tuple((d, ws.shard_dir(d)) for d in drive_ids), out_path, backbone_weights)
    try:
        result = train(cfg, paths, resume=resume, verify_sha256=not no_verify, on_start=on_start, on_step=on_step,
                       on_epoch=on_epoch)
    finally:
        if "cm" in bar:
            bar["cm"].__exit__(None, None, None)
    for w in result.warnings if result.nothing_to_do else ():
        ui.warn(w)
    if result.nothing_to_do == "trained":
        ui.info(f"{out_path}: already trained for {result.epochs} epochs (asked {total_epochs}); nothing to do")
        return
    if result.nothing_to_do == "budget":
        ui.info(f"{out_path}: its {cfg.train.max_minutes:g}-minute budget is spent ({result.epochs} epochs); nothing to do "
                "(raise train.max_minutes to train on)")
        return
    h = result.history[-1]
    recall = result.last_recall_at_1
    # validation runs after the warm-up (and every train.val_every_epochs): a run that ends before it has none
    said = f"{recall:.3f}" if recall == recall else "- (not validated yet: the warm-up or val_every_epochs)"
    ui.info(f"epoch {h['epoch']}: loss {h['loss']:.4f}, validation recall@1 ({cfg.train.val_threshold_m:g} m) "
            f"{said}, {h['images_per_s']:.1f} images/s -> {out_path}")
