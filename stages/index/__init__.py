"""stages.index."""
