"""envs.world."""
