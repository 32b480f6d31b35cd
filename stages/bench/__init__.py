"""stages.bench."""
