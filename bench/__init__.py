"""Benchmarks behind `kites bench ...` and `kites stress`: measured accuracy, stability and capacity."""
