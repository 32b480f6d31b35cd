"""stages.localize."""
