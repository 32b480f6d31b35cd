"""The version of the code that makes shards, part of every ingest fingerprint.

Bump ``SHARD_CODE_VERSION`` whenever a change would make ingest write different shard bytes for the same
log and config (the FoV transform, depth completion, PNG/Parquet encoding, keyframe selection, pose
handling). A shard set made by another version is then re-made by the next ``modalink ingest``, with a
line saying why, instead of the rerun being a no-op on stale shards. The shard contract version
(``schemas.shard.SHARD_CONTRACT``) is in the fingerprint too; it changes when the row layout does.

History:
    1 -- shard sets made before the code version was recorded (their fingerprint has none).
    2 -- Parquet page CRCs written; manifest parts carry row counts; NavSatFix tracks smoothed by
         their covariance before keyframe distances.
"""
from __future__ import annotations

SHARD_CODE_VERSION = 2
