"""Benchmark, evaluation and training scripts (run from the repository root: python -m pipelines.NAME)."""
