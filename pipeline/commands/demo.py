"""`modalink demo`: the whole product on the built-in simulated town, end to end, in one folder.

simulate (map drive 0, query drive 1, short training drives 3-5) -> ingest -> train (tiny preset, on
drive 0 and the training drives, never the query drive) -> build-map (drive 0, 5 m keyframes) ->
localize (drive 1's camera images only, sequence smoothing over the drive) -> evaluate. Each stage runs through the same CLI commands a
user would type, so the demo exercises exactly the product's paths; every artefact stays in ``--out``.
"""
from __future__ import annotations

import time
from pathlib import Path

import click

from schemas.errors import ModalinkError


def _stage(ui, title: str, argv: list[str]) -> float:
    from pipeline.cli import main

    ui.info(f"\n== {title}\n$ modalink {' '.join(argv)}")
    t0 = time.perf_counter()
    code = main(argv)
    wall = time.perf_counter() - t0
    if code != 0:
        raise ModalinkError(f"demo stage '{title}' failed (exit {code}); see the message above, rerun to resume")
    ui.info(f"   ({wall:.1f} s)")
    return wall


@click.command(name="demo")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("demo-out"),
              show_default=True, help="Folder for every artefact (logs, workspace, poses, plots).")
@click.option("--town", type=int, default=0, show_default=True, help="Town seed.")
@click.option("--seconds", type=float, default=None, help="Length of the map and query drives (default: the full loop).")
@click.option("--rate", type=float, default=2.0, show_default=True,
              help="Camera/LiDAR rate of the query and training drives (Hz); 2 Hz at 10 m/s is a frame every 5 m.")
@click.option("--map-rate", type=float, default=5.0, show_default=True,
              help="Camera/LiDAR rate of the map drive (Hz): its frames every metre are training pairs too.")
@click.option("--train-drives", default="3,4,5", show_default=True,
              help="Extra simulated drives (comma-separated numbers, '' for none) whose camera+LiDAR pairs the model "
                   "also trains on: other routes, other light. Never the query drive.")
@click.option("--train-seconds", type=float, default=120.0, show_default=True, help="Length of each extra training drive.")
@click.option("--train-minutes", type=float, default=5.0, show_default=True, help="Training time budget.")
@click.option("--epochs", type=int, default=None, help="Training epochs (default: the tiny preset's).")
@click.option("--sequence", type=int, default=20, show_default=True,
              help="localize --sequence: filter matches over ~N frames (0: each image alone).")
@click.option("--query-drive", type=int, default=1, show_default=True,
              help="Drive to localize: 1 (another traversal, the revisit protocol) or 0 (the mapped drive's own "
                   "camera images, the paper's same-traversal protocol).")
@click.pass_obj
def command(ui, out_dir: Path, town: int, seconds: float | None, rate: float, map_rate: float, train_drives: str,
            train_seconds: float, train_minutes: float, epochs: int | None, sequence: int, query_drive: int) -> None:
    """Simulate a town, ingest, train the tiny preset, build the map, localize a new drive, evaluate.

    Finishes in under 10 minutes on 2 CPU cores; rerunning resumes (finished stages are no-ops).
    """
    try:
        extra = sorted({int(d) for d in train_drives.split(",") if d.strip()})
    except ValueError:
        raise ModalinkError(f"--train-drives {train_drives!r}: expected drive numbers like 3,4,5") from None
    if query_drive in extra or 0 in extra:
        raise ModalinkError(f"--train-drives {train_drives!r} must not hold the map drive 0 or the query drive {query_drive}")
    out_dir = out_dir.resolve()
    logs = out_dir / "logs"
    ws = out_dir / "workspace"
    logs.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    walls: dict[str, float] = {}
    # drive -> (rate, seconds); the map drive at its own (higher) rate
    plan = {0: (map_rate, seconds), query_drive: (rate, seconds) if query_drive else (map_rate, seconds)}
    plan.update({d: (rate, train_seconds) for d in extra})
    drives = {d: logs / f"town{town}_drive{d}.mcap" for d in sorted(plan)}
    for drive, path in drives.items():
        if path.is_file():
            ui.info(f"\n== simulate drive {drive}: {path.name} exists, kept")
            continue
        hz, secs = plan[drive]
        argv = ["simulate", "--town", str(town), "--drive", str(drive), "--out", str(path), "--rate", str(hz)]
        if secs:
            argv += ["--seconds", str(secs)]
        walls[f"simulate drive {drive}"] = _stage(ui, f"simulate drive {drive} (town {town})", argv)
    map_drive = f"town{town}_drive0"
    dense = f"{map_drive}_1m"
    query_log = drives[query_drive]
    query_name = f"town{town}_drive{query_drive}"
    train_logs = [drives[d] for d in extra]
    # the map: drive 0 at the paper's 5 m keyframes; training: every metre of drive 0 plus the extra drives
    walls["ingest"] = _stage(ui, "ingest", ["ingest", *map(str, sorted({drives[0], query_log})), "--workspace", str(ws),
                                            "--preset", "tiny"])
    walls["ingest training pairs"] = _stage(ui, "ingest training pairs (a keyframe every metre)",
                                            ["ingest", str(drives[0]), "--drive-id", dense, "--workspace", str(ws),
                                             "--preset", "tiny", "--spacing-m", "1"])
    if train_logs:
        walls["ingest training pairs"] += _stage(ui, "ingest training drives", ["ingest", *map(str, train_logs), "--workspace",
                                                                               str(ws), "--preset", "tiny", "--spacing-m", "1"])
    train_ids = [dense] + [f"town{town}_drive{d}" for d in extra]
    # --resume: a rerun continues (or, when every epoch is done, keeps) the demo model instead of refusing.
    train = ["train", "--workspace", str(ws), "--drives", ",".join(train_ids), "--preset", "tiny", "--name", "demo", "--resume",
             "--set", f"train.max_minutes={train_minutes}"]
    if epochs:
        train += ["--epochs", str(epochs)]
    walls["train"] = _stage(ui, f"train the tiny preset on {', '.join(train_ids)}", train)
    walls["build-map"] = _stage(ui, f"build the map from {map_drive}",
                                ["build-map", "--workspace", str(ws), "--drives", map_drive, "--model", "demo", "--name", "demo"])
    poses = out_dir / "poses.parquet"
    walls["localize"] = _stage(ui, f"localize {query_name} (camera images only)",
                               ["localize", str(query_log), "--workspace", str(ws), "--map", "demo", "--out", str(poses),
                                "--sequence", str(sequence)])
    walls["evaluate"] = _stage(ui, "evaluate", ["evaluate", str(poses), "--out", str(out_dir / "eval")])
    total = time.perf_counter() - t_start
    ui.info("\n== demo finished in {:.1f} s ({})".format(total, ", ".join(f"{k} {v:.0f} s" for k, v in walls.items())))
    ui.info(f"   artefacts in {out_dir}: logs/, workspace/, poses.parquet, eval/")
