"""End-to-end localize rate (images/s): read camera images from a log, FoV crop, encode, search.

The query log is a simulated drive (stages.simulate, written once into ``work_dir``). The model is either
the workspace's map model (``workspace``) or an untrained network of each preset -- speed does not depend
on the weights. The map is the workspace's (``workspace``) or a flat index of random unit descriptors
of the preset's dimension (``map_keyframes`` of them), so the figure covers search too.

Views: the random map is built with one view per keyframe and again with ``views`` (default 0 and 180
deg: twice the rows), and each is localized per image and with the default smoother (window derived from
the drive's rate), so the cost of a two-view map per query is a ratio measured in the same run.
"""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def _untrained_encoder(preset_name: str, seed: int = 0):
    import torch

    from schemas.config import ModelConfig
    from stages.encoder.api import Encoder
    from stages.encoder.model import ModaLinkNet

    presets = {"paper": ModelConfig(),
               "tiny": ModelConfig(preset="tiny", width=16, blocks=(1, 1, 1), input_width=320, input_height=64,
                                   nmf_components=16, nmf_iterations=8, netvlad_clusters=16)}
    cfg = presets[preset_name]
    torch.manual_seed(seed)
    net = ModaLinkNet(cfg)
    return Encoder(net, cfg, checksum=f"untrained-{preset_name}", manifest={})


def _random_map(dim: int, n: int, seed: int = 0, views: tuple[float, ...] = (0.0,)):
    from schemas.map import IndexSpec, MapManifest
    from stages.index.faiss_index import build_index, normalise, plan_index
    from stages.index.loaded import LoadedMap

    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    rows = n * len(views)  # one row per (keyframe, view), keyframe-major as build-map writes them
    x = normalise(rng.standard_normal((rows, dim), dtype=np.float32))
    spec: IndexSpec = plan_index("flat", rows, dim)
    manifest = MapManifest(name="bench", version="v0001", created_utc="", model_name="bench", model_checksum="",
                           model_config={}, preset="", descriptor_dim=dim, index={}, keyframe_count=rows, drives=["bench-map"],
                           world_frame="map", fov={}, shard_sets={}, shard_set_sha256={}, fingerprint="",
                           view_yaws_deg=[float(v) for v in views])
    yaw = np.tile(np.asarray(views, np.float64), n)
    pose = np.zeros((rows, 7))
    pose[:, 0] = 5.0 * np.repeat(np.arange(n), len(views))
    pose[:, 3:] = Rotation.from_euler("z", yaw[:, None], degrees=True).as_quat()  # each view turned about the up axis
    return LoadedMap(folder=Path("."), manifest=manifest, spec=spec, index=build_index(spec, x),
                     drive=np.asarray(["bench-map"] * rows, dtype=object),
                     keyframe_index=np.repeat(np.arange(n, dtype=np.int32), len(views)),
                     stamp_ns=np.zeros(rows, np.int64), pose=pose, view_yaw_deg=yaw.astype(np.float32))


def bench_localize(work_dir: Path = Path("bench-out") / "localize", quick: bool = False, workspace: str | None = None,
                   map_ref: str | None = None, presets: tuple[str, ...] = ("tiny", "paper"), seconds: float = 8.0,
                   rate_hz: float = 4.0, map_keyframes: int = 2000, batch_size: int = 16,
                   views: tuple[float, ...] = (0.0, 180.0), repeats: int = 3) -> dict:
    """images/s and ms per query of `localize` on a simulated drive, per preset and map views (or the workspace's map)."""
    import torch

    from schemas.config import FovConfig, LocalizeConfig
    from stages.localize.run import localize_log
    from stages.localize.window import DERIVED, sequence_params

    if quick:
        seconds, presets = min(seconds, 4.0), tuple(p for p in presets if p == "tiny") or presets[:1]
        repeats = min(repeats, 2)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    log = work_dir / f"query_{seconds:g}s_{rate_hz:g}hz.mcap"
    if not log.is_file():
        from stages.simulate.drive import SimulateConfig, simulate_drive

        simulate_drive(SimulateConfig(town=0, drive=1, seconds=seconds, rate_hz=rate_hz, odom_rate_hz=max(50.0, rate_hz)), log)
    out: dict = {"setup": {"log": log.name, "torch_threads": torch.get_num_threads(), "batch_size": batch_size,
                           "repeats": repeats}}
    runs: list[tuple[str, object, object, FovConfig]] = []
    if workspace:
        from stages.encoder.api import load_encoder
        from stages.index.loaded import open_map
        from stages.index.store import resolve

        folder, m = resolve(Path(workspace) / "maps", map_ref)
        lmap = open_map(folder)
        enc = load_encoder(Path(workspace) / "models" / m.model_name / "model.pt")
        runs.append((f"{m.name}_{m.version}", enc, lmap, FovConfig()))
    else:
        for p in presets:
            enc = _untrained_encoder(p)
            fov = FovConfig(out_width=enc.config.input_width, out_height=enc.config.input_height)
            for v in dict.fromkeys([(0.0,), tuple(views)]):
                runs.append((f"{p}_{len(v)}view", enc, _random_map(enc.descriptor_dim, map_keyframes, views=v), fov))
    smoother = sequence_params(LocalizeConfig(), DERIVED)
    # "smoothed_centred": the smoother on the drive's centred search (stages/index/centred.py), which
    # long drives without GNSS get; the bench's short drive is centred on purpose (no minimum span)
    kinds = (("per_image", None, False), ("smoothed", smoother, False), ("smoothed_centred", smoother, True))
    cases = [(name, how, enc, lmap, fov, seq, centred) for name, enc, lmap, fov in runs for how, seq, centred in kinds]
    times: dict[tuple[str, str], list[tuple[float, float]]] = {(c[0], c[1]): [] for c in cases}
    counts: dict[str, int] = {}
    for name, _enc, lmap, fov in runs:
        if not lmap.manifest.fov:
            lmap.manifest.fov = {"out_width": fov.out_width, "out_height": fov.out_height}
    # interleaved repeats: a shared, loaded machine drifts; each repeat times every case once
    for _ in range(repeats):
        for name, how, enc, lmap, fov, seq, centred in cases:
            t0, c0 = time.perf_counter(), time.process_time()
            cols, _w = localize_log(log, lmap, enc, fov=fov, batch_size=batch_size, sequence=seq, centring=centred,
                                    centring_min_s=0.0)
            times[(name, how)].append((time.perf_counter() - t0, time.process_time() - c0))
            counts[name] = len(cols["stamp_ns"])
    for name, enc, lmap, _fov in runs:
        row: dict = {"descriptor_dim": int(enc.descriptor_dim), "map_rows": int(lmap.manifest.keyframe_count),
                     "views": len(set(np.asarray(lmap.view_yaw_deg).tolist()))}
        n = counts[name]
        for how, _seq, _centred in kinds:
            wall = float(np.median([t[0] for t in times[(name, how)]]))
            cpu = float(np.median([t[1] for t in times[(name, how)]]))
            row[how] = {"images": n, "wall_s": wall, "images_per_s": n / wall if wall > 0 else None,
                        "ms_per_query": 1e3 * wall / n if n else None, "cpu_ms_per_query": 1e3 * cpu / n if n else None}
        row["centred_vs_uncentred_smoothed_ms_per_query"] = (row["smoothed_centred"]["ms_per_query"] / row["smoothed"]["ms_per_query"]
                                                             if row["smoothed"]["ms_per_query"] else None)
        out[name] = row
    _ratios(out, presets, len(views))
    if not workspace:
        out["smoother_demo_size"] = bench_smoother(300, views, queries=100 if quick else 360, repeats=repeats)
        out["smoother_100k"] = bench_smoother(10_000 if quick else 100_000, views, queries=50 if quick else 200,
                                              repeats=repeats)
    return out


def _ratios(out: dict, presets: tuple[str, ...], n_views: int) -> None:
    """ms per query of the ``n_views`` map against the one-view map (same preset, same run)."""
    for p in presets:
        one, many = out.get(f"{p}_1view"), out.get(f"{p}_{n_views}view")
        if not one or not many or one is many:
            continue
        ratio = {}
        for key in ("ms_per_query", "cpu_ms_per_query"):
            for how in ("per_image", "smoothed"):
                ratio[f"{how}_{key}"] = many[how][key] / one[how][key]
            ratio[f"smoothed_vs_one_view_per_image_{key}"] = many["smoothed"][key] / one["per_image"][key]
        out[f"{p}_{n_views}view_vs_1view"] = ratio


def bench_smoother(n_keyframes: int = 100_000, views: tuple[float, ...] = (0.0, 180.0), queries: int = 200,
                   rate_hz: float = 2.0, repeats: int = 3, seed: int = 0) -> dict:
    """ms per query of the default smoother alone, on a one-view and a ``views`` map of ``n_keyframes``.

    The per-image lists are synthetic (``sequence_search_k`` random rows per query, decreasing scores):
    the smoother's cost depends on the map's row count and the lists' length, not on their content.
    """
    from schemas.config import LocalizeConfig
    from stages.localize.sequence import filter_matches, map_chains
    from stages.localize.window import derived_window, sequence_params

    lc = LocalizeConfig()
    stamps = (1e9 * np.arange(queries) / rate_hz).astype(np.int64)
    cases = {}
    for v in dict.fromkeys([(0.0,), tuple(views)]):
        rows = n_keyframes * len(v)
        pos = np.zeros((rows, 3))
        pos[:, 0] = 5.0 * np.repeat(np.arange(n_keyframes), len(v))
        layout = (np.zeros(rows, np.int64).astype(str), np.repeat(np.arange(n_keyframes), len(v)), pos)
        chains = map_chains(*layout, gap=26, view_yaw_deg=np.tile(np.asarray(v, np.float32), n_keyframes),
                            substeps=lc.sequence_substeps)
        rng = np.random.default_rng(seed)
        ids = np.stack([rng.choice(rows, lc.sequence_search_k, replace=False) for _ in range(queries)])
        scores = np.sort(rng.uniform(0.3, 0.9, ids.shape).astype(np.float32), axis=1)[:, ::-1]
        params = sequence_params(lc, derived_window(stamps, chains.spacing_m).frames)
        cases[len(v)] = (ids, scores, chains, params)
        if v == tuple(views):  # the same map with one state per keyframe, timed beside it below
            whole = map_chains(*layout, gap=26, view_yaw_deg=np.tile(np.asarray(v, np.float32), n_keyframes))
    many = f"{len(views)}view"
    ids, scores, chains, params = cases[len(views)]
    named = {f"{n}view": case for n, case in cases.items()}
    # the multi-view map once more with both directions along a chain free: what the reverse cost costs
    named[f"{many}_no_reverse_cost"] = (ids, scores, chains, replace(params, reverse_cost=0.0))
    # ... and with one state per keyframe (localize.sequence_substeps = 1): what the in-between states cost
    named[f"{many}_whole_keyframes"] = (ids, scores, whole, params)
    walls: dict[str, list[float]] = {name: [] for name in named}
    for _ in range(repeats):  # interleaved: drift on a shared machine hits all alike
        for name, case in named.items():
            t0 = time.process_time()
            filter_matches(case[0], case[1], stamps, case[2], case[3], k=10)
            walls[name].append(time.process_time() - t0)
    out = {f"{name}_cpu_ms_per_query": 1e3 * float(np.median(w)) / queries for name, w in walls.items()}
    if len(views) > 1:
        out["ratio"] = out[f"{many}_cpu_ms_per_query"] / out["1view_cpu_ms_per_query"]
    out["reverse_cost_ratio"] = out[f"{many}_cpu_ms_per_query"] / out[f"{many}_no_reverse_cost_cpu_ms_per_query"]
    out["substeps"] = lc.sequence_substeps
    out["substeps_ratio"] = out[f"{many}_cpu_ms_per_query"] / out[f"{many}_whole_keyframes_cpu_ms_per_query"]
    out.update(fleet_links_figures(n_keyframes, views, stamps, (ids, scores), params, repeats))
    out.update({"map_keyframes": n_keyframes, "queries": queries, "repeats": repeats})
    return out


def fleet_links_figures(n_keyframes: int, views: tuple[float, ...], stamps: np.ndarray, lists: tuple, params,
                        repeats: int, drives: int = 10) -> dict:
    """The smoother on a fleet map: ``n_keyframes`` from ``drives`` drives over one route (a lane apart at
    most, same heading), so every row has links into every other drive (stages/localize/links.py).
    Figures: CPU s to build the links, their count, CPU ms per query with them and without."""
    from scipy.spatial.transform import Rotation

    from stages.localize.links import with_links
    from stages.poses.frames import R_BASE_OPTICAL
    from stages.localize.sequence import filter_matches, map_chains

    v = np.asarray(views, np.float64)
    per = n_keyframes // drives
    rows = per * drives * len(v)
    kf = np.tile(np.repeat(np.arange(per), len(v)), drives)
    drive = np.repeat(np.arange(drives), per * len(v)).astype(str)
    yaw = np.tile(v, per * drives)
    pos = np.zeros((rows, 3))
    pos[:, 0] = 5.0 * kf + np.repeat(np.linspace(0.0, 2.5, drives), per * len(v))  # keyframes at other stations
    pos[:, 1] = np.repeat(np.linspace(0.0, 3.0, drives), per * len(v))
    # the car heads +x; a view yawed by y looks y deg to the left (optical axis z, image y down)
    base = Rotation.from_matrix(R_BASE_OPTICAL)
    quat = (Rotation.from_euler("z", yaw[:, None], degrees=True) * base).as_quat()
    chains = map_chains(drive, kf, pos, gap=26, view_yaw_deg=yaw, substeps=params.substeps)
    t0 = time.process_time()
    linked = with_links(chains, pos, quat, params.link_radius_keyframes, params.link_max_angle_deg)
    build_s = time.process_time() - t0
    ids, scores = lists
    ids = ids % rows
    walls: dict[str, list[float]] = {"with": [], "without": []}
    plain = replace(linked, links=None)
    for _ in range(repeats):
        for name, ch in (("with", linked), ("without", plain)):
            t0 = time.process_time()
            filter_matches(ids, scores, stamps, ch, params, k=10)
            walls[name].append(time.process_time() - t0)
    q = len(stamps)
    with_ms, without_ms = (1e3 * float(np.median(walls[k])) / q for k in ("with", "without"))
    return {"fleet_drives": drives, "fleet_links": len(linked.links), "fleet_link_build_cpu_s": build_s,
            "fleet_cpu_ms_per_query_with_links": with_ms, "fleet_cpu_ms_per_query_without_links": without_ms,
            "fleet_links_ratio": with_ms / without_ms}
