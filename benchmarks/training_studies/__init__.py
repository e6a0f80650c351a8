"""The training studies, run from the repository root as `python -m benchmarks.training_studies.<name>`."""
