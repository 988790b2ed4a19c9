"""Model-development diagnostics and calibrations (python -m pipelines.dev.NAME from the repository root)."""
