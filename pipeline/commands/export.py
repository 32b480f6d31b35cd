"""`modalink export`: poses.parquet -> TUM text (evo_traj / evo_ape) and/or MCAP (Foxglove)."""
from __future__ import annotations

from pathlib import Path

import click

from pipeline.outputs import check_outputs
from pipeline.workspace import Workspace
from schemas.errors import ConfigError


@click.command(name="export")
@click.argument("poses", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--tum", "tum", type=click.Path(dir_okay=False, path_type=Path), default=None, help="Estimated poses as TUM text.")
@click.option("--gt-tum", "gt_tum", type=click.Path(dir_okay=False, path_type=Path), default=None, help="Ground-truth poses as TUM text.")
@click.option("--mcap", "mcap_out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="MCAP with /modalink/pose (PoseStamped) and /modalink/matches (MarkerArray).")
@click.option("--threshold-m", type=float, default=10.0, show_default=True, help="Marker colour: match within this of the truth is green.")
@click.option("--frame-id", default=None, help="frame_id of the exported messages (default: map).")
@click.option("--drive", "drive", default=None, metavar="ID",
              help="The drive to export, for a poses file of several (one trajectory per file).")
@click.pass_obj
def command(ui, poses: Path, tum: Path | None, gt_tum: Path | None, mcap_out: Path | None, threshold_m: float,
            frame_id: str | None, drive: str | None) -> None:
    """Export estimated (and ground-truth) poses for evo and Foxglove."""
    import numpy as np
    import pyarrow.compute as pc

    from schemas.poses import GT_COLS, POSE_COLS
    from stages.evaluate.api import check_threshold_m
    from stages.export.tum import write_tum
    from stages.localize.poses_io import read_poses

    if not (tum or gt_tum or mcap_out):
        raise ConfigError("nothing to export: give --tum FILE, --gt-tum FILE and/or --mcap FILE")
    check_outputs([("--tum", tum), ("--gt-tum", gt_tum), ("--mcap", mcap_out)], [("the poses file", poses)],
                  Workspace.resolve(None))
    check_threshold_m(threshold_m)
    table = read_poses(poses)
    drives = sorted(set(table.column("drive").to_pylist()))
    if drive is not None:
        if drive not in drives:
            raise ConfigError(f"--drive {drive}: not in {poses} (drives: {', '.join(drives) or 'none'})")
        table = table.filter(pc.equal(table["drive"], drive))
    elif len(drives) > 1:
        # one TUM trajectory or pose stream per drive: interleaved drives would go back in time
        raise ConfigError(f"{poses} holds {len(drives)} drives ({', '.join(drives)}); export one at a time with "
                          "--drive ID")
    stamps = table.column("stamp_ns").to_numpy()
    est = np.stack([np.asarray(table.column(c).to_numpy(), dtype=np.float64) for c in POSE_COLS], axis=1)
    gt = np.stack([np.asarray(table.column(c).to_pylist(), dtype=np.float64) for c in GT_COLS], axis=1)
    if tum:
        n = write_tum(tum, stamps, est)
        ui.info(f"wrote {tum} ({n} estimated poses, TUM)")
    if gt_tum:
        n = write_tum(gt_tum, stamps, gt)
        if n == 0:
            ui.warn(f"{poses}: no ground-truth poses; {gt_tum} is empty")
        ui.info(f"wrote {gt_tum} ({n} ground-truth poses, TUM)")
    if mcap_out:
        from stages.export.mcap_poses import write_poses_mcap

        err = np.linalg.norm(est[:, :3] - gt[:, :3], axis=1)
        with np.errstate(invalid="ignore"):
            correct = err <= threshold_m
        n = write_poses_mcap(mcap_out, stamps, est, gt, correct, frame_id or "map")
        ui.info(f"wrote {mcap_out} ({n} poses on /modalink/pose, matches on /modalink/matches)")
