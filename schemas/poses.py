"""The localization-result contract: ``poses.parquet``, one row per query camera image.

Estimated pose = the best map match's ``T_world_cam`` (x, y, z, qx, qy, qz, qw, world frame of the map).
``topk_*`` lists hold the ranked matches (best first), their positions included so ``evaluate`` needs
nothing but this file. Ground truth (``gt_*``, ``error_m``, ``gt_nearest_map_m``) is null when the
query drive has no poses in the map's world frame.

Sequence filter (``localize --sequence N``): the estimate and ``topk_*`` are the filter's, and the
``image_*`` columns keep each image's own best match and ranking so both can be evaluated; without the
filter the ``image_*`` columns are null (the estimate *is* the image's).

``protocol``: 'same-traversal' when the query drive is one of the map's drives (the paper's protocol),
'revisit' otherwise.

File metadata (Parquet key-value): schema name/version, ``modalink.map_name``, ``modalink.map_version``,
``modalink.map_keyframes``, ``modalink.top_k`` (what the user asked for; lists may hold more so that
recall@1 % can be evaluated).

Version history:
    1.0 -- first version.
    1.1 -- adds the nullable ``image_*`` columns (per-image match under the sequence filter) and the
           ``modalink.sequence_window`` metadata; 1.0 files still read (the columns are then absent).
    1.2 -- views and headings (maps of several views per keyframe): ``view_yaw_deg`` of the matched map
           view, ``heading_deg`` (the estimate's heading: the matched view pose's yaw about the world's up
           axis, deg counter-clockwise from world x), ``gt_heading_deg``, ``heading_error_deg`` (absolute
           wrapped difference of the two, [0, 180]), ``gt_heading_to_map_deg`` (true heading against the
           nearest map keyframe's real camera: what ``evaluate`` splits by), and the same for the image's
           own match (``image_view_yaw_deg``, ``image_heading_deg``, ``image_heading_error_deg``); all
           nullable. Metadata ``modalink.sequence_window`` is the window used (derived from the query
           rate by default), ``modalink.sequence_windows`` JSON per drive. ``modalink.map_keyframes``
           counts places (distinct keyframes: recall@1 %'s M), ``modalink.map_rows`` the index rows (one
           per keyframe and view). 1.0 and 1.1 files still read
           (the columns are then absent; ``evaluate`` leaves their rows out of the heading figures).
    1.3 -- GNSS prior (``localize --prior``): ``prior_used`` (the query's search was gated to its fix),
           ``prior_radius_m`` (the gate), ``gnss_x/y/z`` (the fix in the map frame), ``gnss_estimate_m``
           (horizontal distance fix -> estimate), ``gnss_error_m`` (fix -> ground truth: the GNSS-only
           baseline) and ``noprior_error_m`` (the image's global top-1 error: recall without the prior);
           all nullable, absent in older files. With the prior, scores are descriptor score minus the
           prior's cost (stages/localize/prior.py).
    1.4 -- ``margin``: how distinct the estimate is, its score minus the best score of a listed match more
           than ``localize.margin_radius_m`` from it (stages/localize/margin.py; in the units of
           ``score``), and ``image_margin`` the same for the image's own ranking (null when the estimate
           is the image's). ``evaluate`` ranks queries by them for its precision-recall figures. Both
           nullable, absent in older files (which then have no precision-recall figures).
    1.5 -- ``modalink.content_sha256``: the SHA-256 of the other ``modalink.*`` metadata and the column
           names and types (Parquet has no checksum for its footer, where a flipped bit could rename a
           column or change the map's name unseen). Required from 1.5 on; older files still read unsealed.
"""
from __future__ import annotations

import pyarrow as pa

from schemas.versioning import ContractVersion

POSES_CONTRACT = ContractVersion("modalink.poses", 1, 5)

PROTOCOL_REVISIT = "revisit"
PROTOCOL_SAME = "same-traversal"

_f64 = pa.float64()
POSE_COLS = ("x", "y", "z", "qx", "qy", "qz", "qw")
GT_COLS = tuple(f"gt_{c}" for c in POSE_COLS)

POSES_SCHEMA = pa.schema(
    [
        pa.field("stamp_ns", pa.int64(), nullable=False),
        pa.field("query_index", pa.int32(), nullable=False),  # position among this drive's queries
        pa.field("frame_index", pa.int32(), nullable=False),  # index of the camera frame in the log
        pa.field("drive", pa.string(), nullable=False),
        *[pa.field(c, _f64, nullable=False) for c in POSE_COLS],
        pa.field("match_id", pa.int64(), nullable=False),
        pa.field("match_drive", pa.string(), nullable=False),
        pa.field("match_keyframe_index", pa.int32(), nullable=False),
        pa.field("score", pa.float32(), nullable=False),  # inner product of normalised descriptors (centred ones for drives in modalink.centred_drives)
        pa.field("distance", pa.float32(), nullable=False),  # descriptor distance sqrt(2 - 2 score)
        pa.field("topk_ids", pa.list_(pa.int64()), nullable=False),
        pa.field("topk_scores", pa.list_(pa.float32()), nullable=False),
        pa.field("topk_x", pa.list_(_f64), nullable=False),
        pa.field("topk_y", pa.list_(_f64), nullable=False),
        pa.field("topk_z", pa.list_(_f64), nullable=False),
        pa.field("map_name", pa.string(), nullable=False),
        pa.field("map_version", pa.string(), nullable=False),
        pa.field("protocol", pa.string(), nullable=False),
        *[pa.field(c, _f64, nullable=True) for c in GT_COLS],
        pa.field("error_m", _f64, nullable=True),  # |estimated - gt| position
        pa.field("gt_nearest_map_m", _f64, nullable=True),  # distance from gt to the nearest map keyframe
        # 1.1: the image's own match when the sequence filter chose the estimate (null otherwise)
        pa.field("image_match_id", pa.int64(), nullable=True),
        pa.field("image_score", pa.float32(), nullable=True),
        pa.field("image_topk_ids", pa.list_(pa.int64()), nullable=True),
        pa.field("image_topk_x", pa.list_(_f64), nullable=True),
        pa.field("image_topk_y", pa.list_(_f64), nullable=True),
        pa.field("image_topk_z", pa.list_(_f64), nullable=True),
        pa.field("image_error_m", _f64, nullable=True),
        # 1.2: the matched view and the headings (deg, about the world's up axis; see stages/localize/heading.py)
        pa.field("view_yaw_deg", pa.float32(), nullable=True),
        pa.field("heading_deg", _f64, nullable=True),
        pa.field("gt_heading_deg", _f64, nullable=True),
        pa.field("heading_error_deg", _f64, nullable=True),
        pa.field("gt_heading_to_map_deg", _f64, nullable=True),
        pa.field("image_view_yaw_deg", pa.float32(), nullable=True),
        pa.field("image_heading_deg", _f64, nullable=True),
        pa.field("image_heading_error_deg", _f64, nullable=True),
        # 1.3: the GNSS prior
        pa.field("prior_used", pa.bool_(), nullable=True),
        pa.field("prior_radius_m", _f64, nullable=True),
        *[pa.field(c, _f64, nullable=True) for c in ("gnss_x", "gnss_y", "gnss_z")],
        pa.field("gnss_estimate_m", _f64, nullable=True),
        pa.field("gnss_error_m", _f64, nullable=True),
        pa.field("noprior_error_m", _f64, nullable=True),
        # 1.4: how distinct the estimate (and the image's own match) is: stages/localize/margin.py
        pa.field("margin", _f64, nullable=True),
        pa.field("image_margin", _f64, nullable=True),
    ],
    metadata=POSES_CONTRACT.metadata(),
)

IMAGE_COLS = ("image_match_id", "image_score", "image_topk_ids", "image_topk_x", "image_topk_y", "image_topk_z",
              "image_error_m")
PRIOR_COLS = ("prior_used", "prior_radius_m", "gnss_x", "gnss_y", "gnss_z", "gnss_estimate_m", "gnss_error_m",
              "noprior_error_m")
HEADING_COLS = ("view_yaw_deg", "heading_deg", "gt_heading_deg", "heading_error_deg", "gt_heading_to_map_deg",
                "image_view_yaw_deg", "image_heading_deg", "image_heading_error_deg")
MARGIN_COLS = ("margin", "image_margin")
#: columns every readable poses file has (1.0); the 1.1 ``image_*``, 1.2 heading, 1.3 prior and 1.4 margin
#: columns may be absent
REQUIRED_COLS = tuple(f.name for f in POSES_SCHEMA if f.name not in IMAGE_COLS + HEADING_COLS + PRIOR_COLS + MARGIN_COLS)
