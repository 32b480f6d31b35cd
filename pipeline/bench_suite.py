"""`modalink bench all`: every stage's figure function in one run, one JSON report.

The stages are an explicit table (:func:`entries`): each names its function (``module`` and ``function``)
and the keyword options of its quick and full runs. A module that does not import (an optional extra
missing) is recorded as ``{"status": "not available", "reason": ...}``, a function that raises as
``{"status": "failed", "error": ...}``; neither stops the run. An option the function does not take is
an error of the table: the entry fails with a line naming it (nothing is dropped silently). The report
carries the machine (CPU count, torch threads, GPU) and the versions, so two reports can be compared
run against run.
"""
from __future__ import annotations

import importlib
import inspect
import os
import platform
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

REPORT_SCHEMA = "modalink.bench-report"
REPORT_VERSION = "1.0"


@dataclass
class Entry:
    """One figure in the report: its function and the keyword options for --quick / full runs."""

    key: str
    module: str
    function: str
    quick: dict[str, Any] = field(default_factory=dict)
    full: dict[str, Any] = field(default_factory=dict)
    what: str = ""


def entries(work_dir: Path, workspace: Path | None) -> list[Entry]:
    """The figures `bench all` collects, in report order."""
    w = Path(work_dir)
    ws = {"workspace": str(workspace)} if workspace else {}
    return [
        Entry("ingest_vs_cat", "stages.bench.ingest", "bench_ingest",
              {"work_dir": w / "ingest", "size_gb": 0.1}, {"work_dir": w / "ingest", "size_gb": 1.0},
              "ingest of an uncompressed MCAP vs cat: MB/s, bytes read, keyframes/s, peak RSS"),
        Entry("completion_per_crop", "stages.bench.completion", "time_completion",
              {"repeats": 10}, {"repeats": 50}, "eq. 2 depth completion ms per 800x128 crop, projection, FoV transform"),
        Entry("simulate_fps", "stages.bench.simulate", "bench_simulate",
              {"work_dir": w / "simulate", "quick": True}, {"work_dir": w / "simulate"}, "simulator frames/s"),
        Entry("encode", "stages.bench.encode", "bench_encode",
              {"quick": True}, {}, "encoder images/s, eager vs optimised, paper and tiny presets"),
        Entry("search", "stages.bench.search", "bench_search",
              {"quick": True, "n_keyframes": (10_000,)}, {}, "map search latency / RAM, flat vs compact"),
        Entry("localize", "stages.bench.localize", "bench_localize",
              {"quick": True, "work_dir": w / "localize", **ws}, {"work_dir": w / "localize", **ws},
              "end-to-end localize images/s"),
        Entry("ray_scaling", "pipeline.bench_suite", "ray_scaling",
              {"work_dir": w / "ray", "n_logs": 2, "seconds": 2.0}, {"work_dir": w / "ray", "n_logs": 4, "seconds": 4.0},
              "ingest of simulated logs on Ray and the local pool, 1 vs 2 workers"),
        Entry("incremental_map", "stages.bench.incremental", "bench_incremental",
              {"work_dir": w / "incremental", "quick": True}, {"work_dir": w / "incremental"},
              "add a 240-keyframe drive to a 100k-keyframe map vs a full rebuild: s, speed-up, search answers"),
        Entry("large_map", "pipeline.bench_suite", "large_map",
              {"n_keyframes": 100_000, **ws}, {"n_keyframes": 1_000_000, **ws},
              "compact index at 1M keyframes: memory, latency, ANN recall; recall loss on a real map"),
    ]


def unknown_options(fn: Callable, options: dict[str, Any]) -> list[str]:
    """The option names ``fn`` does not take (none when it takes ``**kwargs``)."""
    params = inspect.signature(fn).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return []
    return sorted(set(options) - set(params))


def run_entry(entry: Entry, quick: bool) -> dict[str, Any]:
    """Run one figure function; never raises (no module -> not available; error, unknown option -> failed)."""
    try:
        mod = importlib.import_module(entry.module)
    except ImportError as exc:
        return {"status": "not available", "reason": f"{entry.module}: {exc}"}
    fn = getattr(mod, entry.function, None)
    if not callable(fn):
        return {"status": "not available", "reason": f"{entry.module} has no function {entry.function}"}
    options = entry.quick if quick else entry.full
    unknown = unknown_options(fn, options)
    if unknown:
        takes = ", ".join(inspect.signature(fn).parameters)
        return {"status": "failed", "error": f"{entry.module}.{entry.function} takes no option(s) {', '.join(unknown)} "
                                             f"(it takes: {takes}); fix the entry {entry.key!r} in pipeline/bench_suite.py"}
    t = time.perf_counter()
    try:
        figures = fn(**options)
    except Exception as exc:  # noqa: BLE001 -- one stage's failure is recorded, the report goes on
        last = traceback.extract_tb(exc.__traceback__)[-1]
        return {"status": "failed", "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
                "where": f"{Path(last.filename).name}:{last.lineno}", "bench_s": time.perf_counter() - t}
    return {"status": "ok", "bench_s": time.perf_counter() - t, "function": f"{entry.module}.{fn.__name__}",
            "figures": figures}


def machine() -> dict[str, Any]:
    """What the figures were measured on (so reports from different machines are not mixed up)."""
    info: dict[str, Any] = {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}
    try:
        import torch

        info.update(torch=torch.__version__, torch_threads=torch.get_num_threads(),
                    gpu=torch.cuda.get_device_name(0) if torch.cuda.is_available() else None)
    except ImportError:
        pass
    try:
        import faiss

        info["faiss"] = faiss.__version__
    except ImportError:
        pass
    return info


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("modalink")
    except PackageNotFoundError:
        return "unknown"


def _git_head() -> str | None:
    """The commit the code came from, when run from a checkout (what a report compares against)."""
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).resolve().parents[1],
                             capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def run_all(work_dir: Path, quick: bool, only: tuple[str, ...] = (), workspace: Path | None = None,
            on_entry: Callable[[str, dict], None] | None = None) -> dict[str, Any]:
    """All entries (or ``only`` those keys) -> the report dict."""
    from pipeline.versions import schema_versions

    t0 = time.perf_counter()
    report: dict[str, Any] = {"schema": REPORT_SCHEMA, "schema_version": REPORT_VERSION,
                              "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                              "size": "quick" if quick else "full", "machine": machine(), "versions": {"modalink": _version(), "git": _git_head(), **schema_versions()},
                              "figures": {}}
    for e in entries(Path(work_dir), workspace):
        if only and e.key not in only:
            continue
        res = {"what": e.what, **run_entry(e, quick)}
        report["figures"][e.key] = res
        if on_entry:
            on_entry(e.key, res)
    report["total_s"] = time.perf_counter() - t0
    return report


# --- the two figure sets that compose pipeline/ executors or workspace lookups -------------------------


def ray_scaling(work_dir: Path, n_logs: int = 4, seconds: float = 4.0, executors: tuple[str, ...] = ("ray", "local")) -> dict:
    """Ingest ``n_logs`` simulated ``seconds``-long drives on Ray and the local pool, 1 vs 2 workers."""
    from pipeline.config import preset
    from pipeline.executors import get_executor
    from stages.bench.ray_scaling import scaling_figures, simulated_logs

    logs = simulated_logs(Path(work_dir) / "logs", n_logs, seconds)
    return scaling_figures(lambda name, n: get_executor(name, workers=n), logs, preset("paper"),
                           Path(work_dir) / "shards", executors=executors)


def large_map(n_keyframes: int = 1_000_000, workspace: str | None = None, map_ref: str | None = None,
              distractors: int | None = None, paper_dims: bool = True) -> dict:
    """Large-map figures; the descriptor distribution comes from the workspace's map when it has one.

    ``real_map``: recall@1 flat vs compact on the map, queried with its own drives' camera images
    (same-traversal) and with other ingested drives (revisit) when there are any. ``at_scale``: the
    index at ``n_keyframes`` drawn from the map's fitted mixture (else clustered synthetic);
    ``at_scale_paper_dims``: the same at the paper's 17408 -> 256-D (clustered synthetic), when the
    map's model or size gives a different searched dimension.
    """
    from stages.bench import large_map as lm

    out: dict[str, Any] = {}
    reals = _real_maps(workspace, map_ref)
    if isinstance(reals, str):
        mixture, input_dim = lm.clustered_synthetic(), lm.PAPER_DIM
        out["real_map"] = {"status": "not available", "reason": reals}
    else:
        base = reals[0]
        dim = min(256, len(base.map_desc) - 1)
        _, z = lm.whiten(base.map_desc, dim)
        mixture = lm.fit_mixture(z, source=f"diagonal GMM fitted to the whitened descriptors of map {base.name} "
                                           f"({len(base.map_desc)} keyframes, {base.map_desc.shape[1]}-D model)")
        input_dim = base.map_desc.shape[1]
        out["real_map"] = {}
        for i, real in enumerate(reals):
            # Distractors (the slow part) once, with the first protocol's queries.
            n_distract = (n_keyframes if distractors is None else distractors) if i == 0 else 0
            r = lm.real_map_recall(real, mixture, big_spec_n=n_keyframes, distractors=n_distract)
            r["query_to_true_keyframe_cosine"] = lm.true_match_cosine(real, dim)
            out["real_map"][real.protocol] = r
    out["at_scale"] = lm.large_map_figures(n_keyframes, mixture, input_dim=input_dim)
    if paper_dims and (input_dim != lm.PAPER_DIM or out["at_scale"]["searched_dim"] != 256):
        out["at_scale_paper_dims"] = lm.large_map_figures(n_keyframes, lm.clustered_synthetic(), input_dim=lm.PAPER_DIM)
    return out


def _real_maps(workspace: str | None, map_ref: str | None):
    """RealMaps of the workspace's map: same-traversal, and revisit when other drives exist; or why not."""
    from pipeline.workspace import Workspace
    from schemas.errors import ModalinkError

    ws = Workspace.resolve(workspace)
    try:
        from stages.bench.large_map import load_real_map
        from stages.index.store import resolve
    except ImportError as exc:
        return f"map store not available ({exc})"
    if not ws.map_names():
        return f"no map in workspace {ws.root}; run `modalink demo` or build-map first"
    try:
        version_dir, manifest = resolve(ws.maps_dir, map_ref)
    except ModalinkError as exc:
        return str(exc)
    model_path = ws.model_dir(manifest.model_name) / "model.pt"
    if not model_path.is_file():
        return f"model {manifest.model_name} of map {manifest.name} not in {ws.models_dir}"
    from stages.io.atomic import sha256_file

    if sha256_file(model_path) != manifest.model_checksum:
        return (f"map {manifest.name} {manifest.version} was built with another version of model {manifest.model_name}; "
                f"rebuild it with `modalink build-map --name {manifest.name}`")
    out = [load_real_map(version_dir, [ws.shard_dir(d) for d in manifest.drives], model_path)]
    others = [d for d in ws.drive_ids() if d not in manifest.drives]
    if others:
        out.append(load_real_map(version_dir, [ws.shard_dir(d) for d in others], model_path))
    return out
