"""stages.training."""
