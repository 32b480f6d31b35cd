"""The car's own GNSS as a localization prior: gate each query's search to the map views near its fix.

Per query with a usable fix (the log's GNSS at the query stamp, mapped into the map frame through the
map's georeference):

- **Gate.** The radius is ``max(prior_radius_m, sigma_k * sigma)`` from the fix's covariance; the views
  inside it are found in a :class:`~stages.index.spatial.SpatialGrid` and scored exactly
  (:class:`~stages.index.spatial.ViewScorer`), so the search costs what the gate holds, not the map.
- **Soft cost.** Candidates are ranked by ``score - weight * min((d / scale)^2, 4)`` (``d``: distance
  from the fix, ``scale``: ``sigma_k`` x the fix's sigma, at least ``scale_floor_m``): a Gaussian
  log-prior in descriptor-score units that follows the receiver's own covariance. The global search's
  candidates outside the gate stay in the list with the (capped) cost, so the sequence smoother weighs
  the prior as evidence, not as a wall: a 30 m multipath jump inside a 50 m gate, reported with an
  inflated covariance, moves the path little.
- **Fallbacks to the global search.** A gate whose best score is more than ``fallback_margin`` below the
  global best (nothing in it looks like the image), and a fix far (> ``outlier_m``) from the smoothed
  path (the second pass, see :func:`outlier_fixes`).
- **Outside the map.** When no fix of the drive lies within ``outside_m`` of any map view, the prior is
  dropped with one line: the drive is not inside the map's area.

Pure functions of arrays, except :class:`GatedIndex`, which holds the grid and the scorer of one map.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from schemas.config import LocalizeConfig
from schemas.errors import ConfigError
from stages.index.georef import Georef
from stages.index.spatial import SpatialGrid, ViewScorer


# The prior's cost stops growing at 2 gate radii: candidates further out keep a place at the bottom of the
# list (the smoother can still reach them) without stretching the per-query evidence scale
# ``(s - s_k) / (s_1 - s_k)`` so far that the differences inside the gate vanish.
PENALTY_CAP = 4.0
_CONFIG = LocalizeConfig()


@dataclass(frozen=True)
class PriorParams:
    """GNSS prior settings: each field ``f`` is ``localize.prior_<f>`` of the config, its default from there."""

    radius_m: float = _CONFIG.prior_radius_m  # smallest gate radius
    sigma_k: float = _CONFIG.prior_sigma_k  # gate radius >= sigma_k x the fix's horizontal sigma
    weight: float = _CONFIG.prior_weight  # score units charged at d = radius (grows with (d / radius)^2)
    fallback_margin: float = _CONFIG.prior_fallback_margin  # gate best below global best by more than this: global search
    outlier_m: float = _CONFIG.prior_outlier_m  # fix further than this from the smoothed path: global search (0: 2 x radius)
    outside_m: float = _CONFIG.prior_outside_m  # no fix within this of any map view: the drive is outside the map
    scale_floor_m: float = _CONFIG.prior_scale_floor_m  # the prior's cost scale: sigma_k x the fix's sigma, at least this
    sequence_jump: float = _CONFIG.prior_sequence_jump  # the smoother's jump cost while the prior is on


def prior_params(localize_cfg) -> PriorParams:
    """PriorParams from a LocalizeConfig (``localize.prior_<field>`` for each field).

    Raises:
        ConfigError: ``localize.prior_radius_m`` is not > 0.
    """
    lc = localize_cfg
    if not lc.prior_radius_m > 0:
        raise ConfigError(f"localize.prior_radius_m must be > 0 m, got {lc.prior_radius_m}")
    return PriorParams(**{f.name: getattr(lc, f"prior_{f.name}") for f in fields(PriorParams)})


@dataclass
class QueryPrior:
    """One drive's prior per query: the fix in the map frame, its gate, and whether it is used."""

    xyz: np.ndarray  # (Q, 3) map frame, NaN where no fix
    radius_m: np.ndarray  # (Q,) gate radius, NaN where no fix
    usable: np.ndarray  # (Q,) bool: a fix inside the map area
    warnings: list[str] = field(default_factory=list)
    scale_m: np.ndarray | None = None  # (Q,) distance at which the prior costs ``weight`` (default: radius_m)

    def cost_scale(self) -> np.ndarray:
        return self.radius_m if self.scale_m is None else self.scale_m

    @classmethod
    def none(cls, q: int) -> "QueryPrior":
        return cls(np.full((q, 3), np.nan), np.full(q, np.nan), np.zeros(q, bool))


def query_prior(fixes, stamps_ns: np.ndarray, georef: Georef, map_xy: np.ndarray, params: PriorParams,
                where: str, map_name: str) -> QueryPrior:
    """The prior of each query stamp from the drive's fixes (``stages.sources.gnss.GnssFixes``)."""
    from stages.sources.gnss import fixes_at

    q = len(stamps_ns)
    lat, lon, alt, sigma, ok = fixes_at(fixes, stamps_ns)
    out = QueryPrior.none(q)
    if not ok.any():
        out.warnings.append(f"{where}: no GNSS fix near any query stamp; searching the whole map")
        return out
    xyz = np.full((q, 3), np.nan)
    xyz[ok] = georef.map_from_geodetic(lat[ok], lon[ok], alt[ok])
    from scipy.spatial import cKDTree

    nearest, _ = cKDTree(np.asarray(map_xy)[:, :2]).query(xyz[ok, :2])
    if float(np.min(nearest)) > params.outside_m:
        out.warnings.append(f"{where}: this drive is not inside map {map_name} (its GNSS is {float(np.min(nearest)):.0f} m "
                            f"or more from every map view); searching the whole map without the prior")
        return out
    sig = np.where(np.isfinite(sigma) & (sigma > 0), sigma, 0.0)
    out.xyz = xyz
    out.radius_m = np.where(ok, np.maximum(params.radius_m, params.sigma_k * sig), np.nan)
    far = np.zeros(q, bool)
    far[ok] = nearest > params.outside_m
    out.usable = ok & ~far
    # the prior's cost follows the fix's own uncertainty (a Gaussian log-likelihood), never sharper than scale_floor_m
    out.scale_m = np.where(np.isfinite(sigma) & (sigma > 0), np.maximum(params.sigma_k * sig, params.scale_floor_m),
                           out.radius_m)
    return out


class GatedIndex:
    """A map's views on a spatial grid, with exact scoring of the few in a gate."""

    def __init__(self, index, positions: np.ndarray, cell_m: float = 50.0):
        self.grid = SpatialGrid(positions, cell_m)
        self.scorer = ViewScorer(index)
        self.positions = np.asarray(positions)

    def search(self, queries: np.ndarray, centers: np.ndarray, radii: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-k (scores, ids) of each query among the views within its gate (-1 / -inf pad)."""
        from stages.index.faiss_index import normalise

        qt = self.scorer.transform(normalise(queries))
        out_s = np.full((len(qt), k), -np.inf, np.float32)
        out_i = np.full((len(qt), k), -1, np.int64)
        for n in range(len(qt)):
            if not np.isfinite(radii[n]):
                continue
            ids = self.grid.within(centers[n], float(radii[n]))
            s = self.scorer.score(qt[n], ids)
            top = np.argsort(-s, kind="stable")[:k]
            out_s[n, :len(top)], out_i[n, :len(top)] = s[top], ids[top]
        return out_s, out_i


def fuse(global_scores: np.ndarray, global_ids: np.ndarray, gated_scores: np.ndarray, gated_ids: np.ndarray,
         positions: np.ndarray, prior: QueryPrior, use: np.ndarray, params: PriorParams, k: int,
         doubted: np.ndarray | None = None):
    """Per query: the gate's and the global search's candidates ranked by score minus the prior's cost.

    Rows where ``use`` is False keep the global lists unchanged; ``doubted`` rows keep their gate but
    pay no cost (a fix the smoothed path disagrees with). Returns (scores, ids) with ``k`` columns (the
    fused score: what the sequence smoother takes as evidence).
    """
    Q = len(global_ids)
    out_s = np.full((Q, k), -np.inf, np.float32)
    out_i = np.full((Q, k), -1, np.int64)
    for n in range(Q):
        if not use[n]:
            g = global_ids[n, :k]
            out_s[n, :len(g)], out_i[n, :len(g)] = global_scores[n, :k], g
            continue
        ids = np.concatenate([gated_ids[n], global_ids[n]])
        s = np.concatenate([gated_scores[n], global_scores[n]]).astype(np.float64)
        ok = ids >= 0
        ids, s = ids[ok], s[ok]
        ids, first = np.unique(ids, return_index=True)  # a view in both lists: same score
        s = s[first]
        d = np.linalg.norm(positions[ids, :2] - prior.xyz[n, :2], axis=1)
        weight = 0.0 if doubted is not None and doubted[n] else params.weight
        fused = s - weight * np.minimum((d / prior.cost_scale()[n]) ** 2, PENALTY_CAP)
        top = np.argsort(-fused, kind="stable")[:k]
        out_s[n, :len(top)], out_i[n, :len(top)] = fused[top], ids[top]
    return out_s, out_i


def gate_rejected(global_scores: np.ndarray, gated_scores: np.ndarray, params: PriorParams) -> np.ndarray:
    """(Q,) True where the gate's best view scores far below the global best (nothing there looks alike)."""
    gbest = global_scores[:, 0] if global_scores.size else np.zeros(0)
    best = gated_scores[:, 0] if gated_scores.size else np.full(len(gbest), -np.inf)
    return ~np.isfinite(best) | (best < gbest - params.fallback_margin)


def outlier_fixes(prior: QueryPrior, estimate_xyz: np.ndarray, params: PriorParams) -> tuple[np.ndarray, np.ndarray]:
    """(outliers, doubted) (Q,): fixes further from the smoothed estimate than ``outlier_m`` (default
    2 x radius: the gate cannot hold the place, search globally), or than 2 x the cost scale (the gate
    can: keep it, drop the cost -- a multipath jump must not pull the path)."""
    limit = params.outlier_m if params.outlier_m > 0 else 2.0 * prior.radius_m
    d = np.linalg.norm(prior.xyz[:, :2] - np.asarray(estimate_xyz)[:, :2], axis=1)
    out = prior.usable & (d > limit)
    return out, prior.usable & ~out & (d > 2.0 * prior.cost_scale())


def prior_columns(prior: QueryPrior, used: np.ndarray, estimate_xyz: np.ndarray, gt_xyz: np.ndarray | None,
                  noprior_xyz: np.ndarray | None = None) -> dict[str, list]:
    """The poses columns of the prior (see schemas/poses.py 1.2)."""
    q = len(used)

    def nullable(a):
        return [None if not np.isfinite(v) else float(v) for v in a]

    gnss = prior.xyz
    has = np.isfinite(gnss).all(axis=1)
    est = np.asarray(estimate_xyz, np.float64)
    to_est = np.where(has, np.linalg.norm(gnss[:, :2] - est[:, :2], axis=1), np.nan)
    cols = {"prior_used": [bool(u) for u in used], "prior_radius_m": nullable(np.where(used, prior.radius_m, np.nan)),
            "gnss_x": nullable(gnss[:, 0]), "gnss_y": nullable(gnss[:, 1]), "gnss_z": nullable(gnss[:, 2]),
            "gnss_estimate_m": nullable(to_est)}
    if gt_xyz is not None:
        g = np.asarray(gt_xyz, np.float64)
        cols["gnss_error_m"] = nullable(np.where(has, np.linalg.norm(gnss[:, :2] - g[:, :2], axis=1), np.nan))
    else:
        cols["gnss_error_m"] = [None] * q
    if noprior_xyz is not None and gt_xyz is not None:
        cols["noprior_error_m"] = nullable(np.linalg.norm(np.asarray(noprior_xyz)[:, :3] - np.asarray(gt_xyz)[:, :3], axis=1))
    else:
        cols["noprior_error_m"] = [None] * q
    return cols


PRIOR_MODES = ("auto", "gnss", "none")


def plan_prior(index, stamps_ns: np.ndarray, lmap, mode: str, params: PriorParams) -> tuple[QueryPrior | None, list[str]]:
    """Decide whether a drive is localized with its GNSS prior; (None, warnings) when not.

    ``mode`` 'auto': when the log has GNSS and the map is georeferenced; 'gnss': required (a map
    without a georeference is a ConfigError; a log without GNSS a warning); 'none': never.
    """
    from schemas.errors import ConfigError

    if mode == "none":
        return None, []
    m = lmap.manifest
    georef = Georef.from_dict(getattr(m, "georef", None))
    where = str(index.log_path)
    if georef is None:
        if mode == "gnss":
            why = (getattr(m, "georef", None) or {}).get("reason", "it was built before maps recorded their georeference")
            raise ConfigError(f"map {m.name} {m.version} is not georeferenced ({why}); localize with --prior none, "
                              "or rebuild the map from drives ingested with their GNSS")
        return None, []
    fixes = getattr(index, "gnss", None)
    if fixes is None or len(fixes) == 0:
        return None, [f"{where}: no usable GNSS fixes (NavSatFix / OXTS; the reader's warnings say why any were "
                      "dropped); searching the whole map"] if mode == "gnss" else []
    prior = query_prior(fixes, stamps_ns, georef, lmap.positions, params, where, m.name)
    return (prior if prior.usable.any() else None), prior.warnings


def gated_index(lmap, centred: bool = False) -> GatedIndex:
    """The map's :class:`GatedIndex` over its stored or (``centred``) centred rows, built once per opened
    map (the grid costs ~0.1 s per 1M views)."""
    cache = getattr(lmap, "_gated_index", None)
    if not isinstance(cache, dict):
        cache = lmap._gated_index = {}
    if centred not in cache:
        cache[centred] = GatedIndex(lmap.centred_index().index if centred else lmap.index, lmap.positions)
    return cache[centred]


def columns_with_prior(plan, lmap, scores: np.ndarray, ids: np.ndarray, gated: tuple[np.ndarray, np.ndarray] | None,
                       prior: QueryPrior | None, params: PriorParams, sequence, keep: int, result_columns) -> dict[str, list]:
    """Poses columns for one drive with the prior applied (``result_columns``: the run's own, unchanged)."""
    q = len(ids)
    if prior is None or gated is None:
        cols = result_columns(plan, lmap, scores, ids, sequence, keep=keep)
        cols.update(prior_columns(QueryPrior.none(q), np.zeros(q, bool), _xyz(cols), None))
        return cols
    k = ids.shape[1]
    smoothing = sequence is not None and getattr(sequence, "window", 0) > 0
    if smoothing:
        sequence = replace(sequence, jump=params.sequence_jump)
    use = prior.usable & ~gate_rejected(scores, gated[0], params)
    cols = result_columns(plan, lmap, *fuse(scores, ids, *gated, lmap.positions, prior, use, params, k), sequence, keep=keep)
    if smoothing:
        far, doubted = outlier_fixes(prior, _xyz(cols), params)
        if (far & use).any() or (doubted & use).any():  # fixes the whole drive's path disagrees with
            use &= ~far
            cols = result_columns(plan, lmap, *fuse(scores, ids, *gated, lmap.positions, prior, use, params, k, doubted & use),
                                  sequence, keep=keep)
    gt = np.array([[np.nan if v is None else v for v in cols[c]] for c in ("gt_x", "gt_y", "gt_z")]).T if q else None
    if gt is not None and not np.isfinite(gt).any():
        gt = None
    cols.update(prior_columns(prior, use, _xyz(cols), gt, noprior_xyz=lmap.positions[ids[:, 0]] if q else None))
    return cols


def _xyz(cols: dict[str, list]) -> np.ndarray:
    return np.stack([np.asarray(cols[c], np.float64) for c in ("x", "y", "z")], axis=1) if len(cols["x"]) else np.zeros((0, 3))
