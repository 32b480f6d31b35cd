"""`modalink evaluate`: recall@N tables, metrics.json and plots from a poses.parquet."""
from __future__ import annotations

from pathlib import Path

import click

from schemas.errors import ConfigError


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


@click.command(name="evaluate")
@click.argument("poses", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder for metrics.json and plots (default: <poses>-eval beside the file).")
@click.option("--threshold-m", type=float, default=10.0, show_default=True, help="A match is correct within this distance.")
@click.pass_obj
def command(ui, poses: Path, out_dir: Path | None, threshold_m: float) -> None:
    """recall@1/5/10/1% within --threshold-m, a 5-50 m sweep, metrics.json, recall curve and trajectory PNGs."""
    import numpy as np

    from stages.evaluate.plots import plot_recall_curve, plot_trajectory
    from stages.evaluate.run import correct_mask, evaluate_table, query_arrays
    from stages.io.atomic import write_json_atomic
    from stages.localize.poses_io import read_poses

    if not threshold_m > 0:
        raise ConfigError(f"--threshold-m must be > 0, got {threshold_m}")
    table = read_poses(poses)
    metrics = evaluate_table(table, threshold_m, where=str(poses))
    out_dir = out_dir or poses.with_name(poses.stem + "-eval")
    out_dir.mkdir(parents=True, exist_ok=True)
    ui.info(f"map {metrics['map_name']} {metrics['map_version']} ({metrics['map_keyframes']} keyframes), "
            f"threshold {threshold_m:g} m")
    rows = []
    seq = metrics.get("sequence_window", 0)
    how = "smoothed" if metrics.get("sequence_mode") == "smooth" else "filtered"
    ranked = [(f"{p} (sequence {how}, ~{seq} frames)" if seq else p, r) for p, r in metrics["protocols"].items()]
    ranked += [(f"{p} (each image alone)", r) for p, r in metrics.get("image_only", {}).items()]
    for proto, r in ranked:
        rows.append([proto, r["queries"], r["evaluable"], r["excluded_no_gt"] + r["excluded_unmapped"],
                     _pct(r["recall@1"]), _pct(r["recall@5"]), _pct(r["recall@10"]), f"{_pct(r['recall@1%'])} (N={r['one_percent_n']})"])
    ui.table(["protocol", "queries", "evaluable", "excluded", "R@1", "R@5", "R@10", "R@1%"], rows)
    from pipeline.recall_report import HEADING_HEADERS, heading_rows

    h_rows, notes = heading_rows(metrics)
    if h_rows:
        ui.info("\nby heading against the nearest mapped keyframe (same direction < 45 deg, opposite > 135 deg, "
                "crossing between); heading ok: estimated heading within 45 deg")
        ui.table(HEADING_HEADERS, h_rows)
    for note in notes:
        ui.info(f"note: {note}")
    for proto, r in metrics["protocols"].items():
        ui.info(f"\nsweep ({proto}): R@1 by threshold")
        ui.table(["threshold_m", "evaluable", "R@1", "R@5", "R@1%"],
                 [[f"{s['threshold_m']:g}", s["evaluable"], _pct(s["recall@1"]), _pct(s["recall@5"]), _pct(s["recall@1%"])] for s in r["sweep"]])
    _print_prior(ui, metrics.get("gnss_prior"), threshold_m)
    write_json_atomic(out_dir / "metrics.json", metrics)
    plot_recall_curve(metrics, out_dir / "recall_at_n.png")
    a = query_arrays(table)
    correct, evaluable = correct_mask(table, threshold_m)
    have = np.isfinite(a["gt"][:, 0])
    plot_trajectory(a["gt"][have][:, :2], correct[have], evaluable[have], a["est"][:, :2], out_dir / "trajectory.png", threshold_m)
    ui.info(f"\nwrote {out_dir / 'metrics.json'}, recall_at_n.png, trajectory.png")


def _print_prior(ui, p: dict | None, threshold_m: float) -> None:
    """The GNSS prior's lines: use, recall with / without it, and the GNSS-only baseline."""
    if not p:
        return
    def m(v):
        return "-" if v is None else f"{v:.1f} m"
    ui.info(f"\nGNSS prior: used for {p['prior_used']} of {p['queries']} queries ({_pct(p['prior_used_share'])})")
    rows = [["estimate", _pct(p.get("recall@1_estimate")), m(p["estimate_median_error_m"]), m(p["estimate_p95_error_m"])]]
    if "recall@1_image_with_prior" in p:
        rows.append(["each image, with the prior", _pct(p["recall@1_image_with_prior"]), "", ""])
    if "recall@1_image_without_prior" in p:
        rows.append(["each image, without the prior", _pct(p["recall@1_image_without_prior"]), "", ""])
    rows.append(["GNSS alone (baseline)", _pct(p.get("recall@1_gnss_only")), m(p["gnss_median_error_m"]), m(p["gnss_p95_error_m"])])
    ui.table(["position from", f"R@1 ({threshold_m:g} m)", "median error", "p95 error"], rows)
