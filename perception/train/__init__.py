"""perception.train."""
