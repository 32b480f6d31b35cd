"""`modalink demo`: the whole product on the built-in simulated town, end to end, in one folder.

simulate (map drive 0 + query drive 1) -> ingest -> train (tiny preset) -> build-map (drive 0) ->
localize (drive 1's camera images only) -> evaluate. Each stage runs through the same CLI commands a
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
@click.option("--seconds", type=float, default=None, help="Length of each simulated drive (default: the full loop).")
@click.option("--rate", type=float, default=2.0, show_default=True,
              help="Camera/LiDAR rate of the simulated drives (Hz); 2 Hz at 10 m/s is one frame per 5 m keyframe.")
@click.option("--train-minutes", type=float, default=5.0, show_default=True, help="Training time budget.")
@click.option("--epochs", type=int, default=None, help="Training epochs (default: the tiny preset's).")
@click.option("--query-drive", type=int, default=1, show_default=True,
              help="Drive to localize: 1 (another traversal, the revisit protocol) or 0 (the mapped drive's own "
                   "camera images, the paper's same-traversal protocol).")
@click.pass_obj
def command(ui, out_dir: Path, town: int, seconds: float | None, rate: float, train_minutes: float, epochs: int | None,
            query_drive: int) -> None:
    """Simulate a town, ingest, train the tiny preset, build the map, localize a new drive, evaluate.

    Finishes in about 10 minutes on 2 CPU cores; rerunning resumes (finished stages are no-ops).
    """
    out_dir = out_dir.resolve()
    logs = out_dir / "logs"
    ws = out_dir / "workspace"
    logs.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    walls: dict[str, float] = {}
    drives = {d: logs / f"town{town}_drive{d}.mcap" for d in sorted({0, query_drive})}
    for drive, path in drives.items():
        if path.is_file():
            ui.info(f"\n== simulate drive {drive}: {path.name} exists, kept")
            continue
        argv = ["simulate", "--town", str(town), "--drive", str(drive), "--out", str(path), "--rate", str(rate)]
        if seconds:
            argv += ["--seconds", str(seconds)]
        walls[f"simulate drive {drive}"] = _stage(ui, f"simulate drive {drive} (town {town})", argv)
    walls["ingest"] = _stage(ui, "ingest", ["ingest", *map(str, drives.values()), "--workspace", str(ws), "--preset", "tiny"])
    map_drive = f"town{town}_drive0"
    query_log = drives[query_drive]
    query_name = f"town{town}_drive{query_drive}"
    # --resume: a rerun continues (or, when every epoch is done, keeps) the demo model instead of refusing.
    train = ["train", "--workspace", str(ws), "--drives", map_drive, "--preset", "tiny", "--name", "demo", "--resume",
             "--set", f"train.max_minutes={train_minutes}"]
    if epochs:
        train += ["--epochs", str(epochs)]
    walls["train"] = _stage(ui, f"train the tiny preset on {map_drive}", train)
    walls["build-map"] = _stage(ui, f"build the map from {map_drive}",
                                ["build-map", "--workspace", str(ws), "--drives", map_drive, "--model", "demo", "--name", "demo"])
    poses = out_dir / "poses.parquet"
    walls["localize"] = _stage(ui, f"localize {query_name} (camera images only)",
                               ["localize", str(query_log), "--workspace", str(ws), "--map", "demo", "--out", str(poses)])
    walls["evaluate"] = _stage(ui, "evaluate", ["evaluate", str(poses), "--out", str(out_dir / "eval")])
    total = time.perf_counter() - t_start
    ui.info("\n== demo finished in {:.1f} s ({})".format(total, ", ".join(f"{k} {v:.0f} s" for k, v in walls.items())))
    ui.info(f"   artefacts in {out_dir}: logs/, workspace/, poses.parquet, eval/")
