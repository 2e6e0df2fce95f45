"""Benchmarks behind `jaxcaustics bench` (timed against baselines in the same process)."""
