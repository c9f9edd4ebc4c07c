"""envs.render."""
