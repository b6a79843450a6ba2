"""The benchmarks and the thesis' experiments: each runs as ``python -m experiments.NAME`` from the repository root."""
