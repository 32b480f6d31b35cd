"""stages.encoder."""
