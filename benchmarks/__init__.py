"""The benchmarks, run from the repository root as `python -m benchmarks.<name>` (not installed)."""
