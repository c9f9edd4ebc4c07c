"""Speed and quality benchmarks. Each writes a JSON of named figures (see _common)."""
