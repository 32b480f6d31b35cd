"""Shard sink and reader: Parquet parts of keyframes (see schemas/shard.py)."""
