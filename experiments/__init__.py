"""The benchmarks and the thesis' experiments: each script runs as ``python -m experiments.NAME`` from the repository root."""
