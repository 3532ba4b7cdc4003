"""Benchmarks of lightslice-mi: ``python -m benchmarks.<name>``; results go to ``benchmarks/results/``."""
