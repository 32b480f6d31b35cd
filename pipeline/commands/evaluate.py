"""`modalink evaluate`: recall@N tables, metrics.json and plots from a poses.parquet."""
from __future__ import annotations

from pathlib import Path

import click

from pipeline.outputs import check_outputs
from pipeline.workspace import Workspace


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
    from stages.evaluate.api import EvaluatePaths, evaluate

    out_dir = out_dir or poses.with_name(poses.stem + "-eval")
    check_outputs([("--out", out_dir)], [("the poses file", poses)], Workspace.resolve(None), folders=True)
    res = evaluate(EvaluatePaths(poses, out_dir), threshold_m)
    metrics = res.metrics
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
    _print_precision(ui, ranked)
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
    ui.info(f"\nwrote {res.metrics_json}, {res.recall_plot.name}, {res.trajectory_plot.name}")


def _print_precision(ui, ranked: list[tuple[str, dict]]) -> None:
    """Precision-recall with estimates kept by their margin (poses >= 1.4): every query counts, off-map ones as false."""
    from stages.evaluate.precision import PRECISION_LEVELS

    rows = [[proto, _pct(p["ap"]), *[_pct(p[f"recall_at_p{round(x * 100)}"]) for x in PRECISION_LEVELS]]
            for proto, p in ((proto, r.get("precision")) for proto, r in ranked) if p]
    if not rows:
        return
    ui.info("\nkeeping only confident estimates (ranked by margin; an off-map query kept counts as wrong): "
            "average precision, recall at a precision")
    ui.table(["protocol", "AP", *[f"R@P{round(x * 100)}" for x in PRECISION_LEVELS]], rows)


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
