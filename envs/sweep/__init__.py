"""envs.sweep."""
