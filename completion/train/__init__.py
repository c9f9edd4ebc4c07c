"""completion.train.trainer."""
