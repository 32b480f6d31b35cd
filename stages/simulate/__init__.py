"""stages.simulate."""
