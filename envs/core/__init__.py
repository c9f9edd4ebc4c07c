"""envs.core."""
