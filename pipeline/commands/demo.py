"""`modalink demo`: the whole product on the built-in simulated town, end to end, in one folder.

simulate (map drive 0, query drive 1, reversed drive 2, short training drives 3-5) -> ingest -> train (tiny
preset, on drive 0 and the training drives, never a query drive) -> build-map (drive 0, 5 m keyframes) ->
localize (drive 1's camera images only, as a user types it: smoothed, window from the frame rate) ->
evaluate; then the same for drive 2, the loop driven the other way, and both recall tables side by side.
Each stage runs through the same CLI commands a user would type, so the demo exercises exactly the
product's paths; every artefact stays in ``--out``. Training is bounded by wall time, and on a slow machine
it gets what the stages before it leave of the demo's budget (``training_minutes``).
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
@click.option("--train-minutes", type=float, default=4.5, show_default=True,
              help="Training time budget (at most; see --budget-minutes).")
@click.option("--budget-minutes", type=float, default=9.5, show_default=True,
              help="The whole demo's time budget: on a machine where simulating and ingesting take long, training "
                   "gets what they leave (at most --train-minutes, at least 0.5). 0: train --train-minutes whatever "
                   "the rest takes.")
@click.option("--epochs", type=int, default=None, help="Training epochs (default: the tiny preset's).")
@click.option("--sequence", default=None,
              help="localize --sequence N|auto|0 (default: none given, localize's own default: smoothed, window "
                   "from the frame rate).")
@click.option("--query-drive", type=int, default=1, show_default=True,
              help="Drive to localize: 1 (another traversal, the revisit protocol) or 0 (the mapped drive's own "
                   "camera images, the paper's same-traversal protocol).")
@click.option("--reversed-drive", "reversed_drive", type=int, default=2, show_default=True,
              help="A second query drive localized against the same map: 2 is drive 0's loop driven the other way "
                   "(-1: none).")
@click.pass_obj
def command(ui, out_dir: Path, town: int, seconds: float | None, rate: float, map_rate: float, train_drives: str,
            train_seconds: float, train_minutes: float, budget_minutes: float, epochs: int | None, sequence: str | None,
            query_drive: int, reversed_drive: int) -> None:
    """Simulate a town, ingest, train the tiny preset, build the map, localize a new drive, evaluate.

    Finishes in under 10 minutes on 2 CPU cores; rerunning resumes (finished stages are no-ops).
    """
    extra = training_drives(train_drives, query_drive, reversed_drive)
    out_dir = out_dir.resolve()
    logs = out_dir / "logs"
    ws = out_dir / "workspace"
    logs.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    walls: dict[str, float] = {}
    plan = drive_plan(extra, query_drive, reversed_drive, seconds, rate, map_rate, train_seconds)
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
    # every metre of drive 0 and of the training drives in one call: the process pool ingests them side by side
    dense_logs = [drives[0], *train_logs]
    dense_ids = [dense] + [f"town{town}_drive{d}" for d in extra]
    walls["ingest training pairs"] = _stage(
        ui, "ingest training pairs (a keyframe every metre of drive 0 and the training drives)",
        ["ingest", *map(str, dense_logs), *[a for i in dense_ids for a in ("--drive-id", i)], "--workspace", str(ws),
         "--preset", "tiny", "--spacing-m", "1"])
    train_ids = dense_ids
    train_minutes = _training_minutes(ui, out_dir, train_minutes, budget_minutes, time.perf_counter() - t_start)
    # --resume: a rerun continues (or, when every epoch is done, keeps) the demo model instead of refusing.
    train = ["train", "--workspace", str(ws), "--drives", ",".join(train_ids), "--preset", "tiny", "--name", "demo", "--resume",
             "--set", f"train.max_minutes={train_minutes:g}"]
    if epochs:
        train += ["--epochs", str(epochs)]
    walls["train"] = _stage(ui, f"train the tiny preset on {', '.join(train_ids)}", train)
    walls["build-map"] = _stage(ui, f"build the map from {map_drive}",
                                ["build-map", "--workspace", str(ws), "--drives", map_drive, "--model", "demo", "--name", "demo"])
    queries = [(query_name, query_log, out_dir / "poses.parquet", out_dir / "eval")]
    if reversed_drive >= 0:
        name = f"town{town}_drive{reversed_drive}"
        queries.append((name, drives[reversed_drive], out_dir / f"poses_drive{reversed_drive}.parquet",
                        out_dir / f"eval_drive{reversed_drive}"))
    for name, log, poses, eval_dir in queries:
        argv = ["localize", str(log), "--workspace", str(ws), "--map", "demo", "--out", str(poses)]
        if sequence is not None:
            argv += ["--sequence", str(sequence)]
        walls[f"localize {name}"] = _stage(ui, f"localize {name} (camera images only)", argv)
        walls[f"evaluate {name}"] = _stage(ui, f"evaluate {name}", ["evaluate", str(poses), "--out", str(eval_dir)])
    _side_by_side(ui, [(name, eval_dir) for name, _log, _p, eval_dir in queries])
    total = time.perf_counter() - t_start
    ui.info("\n== demo finished in {:.1f} s ({})".format(total, ", ".join(f"{k} {v:.0f} s" for k, v in walls.items())))
    extra_out = f", poses_drive{reversed_drive}.parquet, eval_drive{reversed_drive}/" if reversed_drive >= 0 else ""
    ui.info(f"   artefacts in {out_dir}: logs/, workspace/, poses.parquet, eval/{extra_out}")


BUDGET_FILE = "demo_budget.json"
MIN_TRAIN_MINUTES = 0.5


def training_minutes(cap_minutes: float, budget_minutes: float, elapsed_s: float) -> float:
    """Training minutes that keep the whole demo within ``budget_minutes``, given the ``elapsed_s`` seconds
    the stages before training took: at most ``cap_minutes``, at least ``MIN_TRAIN_MINUTES``.

    What follows training (its own setup and save, build-map, two localizes, two evaluates) is reserved as
    10 s + 15 % of the time before it: it runs the same kind of work (rendering, encoding, log reading) on a
    smaller share of the frames, so it slows down with the machine as the stages before it do.
    ``budget_minutes`` <= 0: the cap alone.
    """
    if budget_minutes <= 0:
        return cap_minutes
    reserve_s = 10.0 + 0.15 * elapsed_s
    left_min = (budget_minutes * 60.0 - elapsed_s - reserve_s) / 60.0
    return round(max(min(cap_minutes, MIN_TRAIN_MINUTES), min(cap_minutes, left_min)), 2)


def _training_minutes(ui, out_dir: Path, cap_minutes: float, budget_minutes: float, elapsed_s: float) -> float:
    """The demo's training budget, fixed the first time training starts (kept in ``BUDGET_FILE``) so that a
    rerun resumes the same training instead of stretching it by the time the skipped stages saved."""
    from stages.io.atomic import write_json_atomic

    path = out_dir / BUDGET_FILE
    asked = {"train_minutes": cap_minutes, "budget_minutes": budget_minutes}
    kept = _kept_minutes(path, asked)
    if kept is not None:
        return kept
    minutes = training_minutes(cap_minutes, budget_minutes, elapsed_s)
    if minutes < cap_minutes:
        ui.info(f"\n== training budget {minutes:g} min (not {cap_minutes:g}): the stages before it took {elapsed_s:.0f} s "
                f"of the {budget_minutes:g}-minute demo budget")
    write_json_atomic(path, {**asked, "chosen_train_minutes": minutes, "elapsed_before_s": round(elapsed_s, 1)})
    return minutes


def _kept_minutes(path: Path, asked: dict) -> float | None:
    """The training minutes ``BUDGET_FILE`` keeps for these options; None when it is absent, unreadable, from
    other options or not a budget this demo could have chosen (0 < minutes <= the cap): then choose again."""
    import json
    import math

    try:
        kept = json.loads(path.read_bytes())
        if not isinstance(kept, dict) or {k: kept.get(k) for k in asked} != asked:
            return None
        minutes = float(kept["chosen_train_minutes"])
    except (OSError, ValueError, KeyError, TypeError):  # absent, not JSON or not text, no number
        return None
    return minutes if math.isfinite(minutes) and 0 < minutes <= asked["train_minutes"] else None


def _side_by_side(ui, evaluated: list[tuple[str, Path]]) -> None:
    """The query drives' recall@1 (smoothed and per image) and heading-correct rates in one table."""
    import json

    from pipeline.recall_report import SUMMARY_HEADERS, summary_row

    rows = [summary_row(name, json.loads((eval_dir / "metrics.json").read_text())) for name, eval_dir in evaluated]
    ui.info("\n== recall@1 within 10 m, each query drive against the map of drive 0")
    ui.table(SUMMARY_HEADERS, rows)


def training_drives(train_drives: str, query_drive: int, reversed_drive: int) -> list[int]:
    """``--train-drives`` as sorted drive numbers; none may be the map drive 0 or a query drive."""
    try:
        extra = sorted({int(d) for d in train_drives.split(",") if d.strip()})
    except ValueError:
        raise ModalinkError(f"--train-drives {train_drives!r}: expected drive numbers like 3,4,5") from None
    if query_drive in extra or 0 in extra or reversed_drive in extra:
        raise ModalinkError(f"--train-drives {train_drives!r} must not hold the map drive 0 or a query drive "
                            f"({query_drive}, {reversed_drive})")
    if reversed_drive in (0, query_drive):
        raise ModalinkError(f"--reversed-drive {reversed_drive} must differ from the map drive 0 and --query-drive {query_drive}")
    return extra


def drive_plan(extra: list[int], query_drive: int, reversed_drive: int, seconds: float | None, rate: float,
               map_rate: float, train_seconds: float) -> dict[int, tuple[float, float | None]]:
    """drive -> (camera/LiDAR rate Hz, seconds) of every drive the demo simulates; the map drive (and a
    query drive 0, the mapped drive itself) at the map's own higher rate."""
    plan = {0: (map_rate, seconds), query_drive: (rate, seconds) if query_drive else (map_rate, seconds)}
    plan.update({d: (rate, train_seconds) for d in extra})
    if reversed_drive >= 0:
        plan[reversed_drive] = (rate, seconds)
    return plan
