"""pushjax: GPU-batched model predictive control in JAX for pushing a block with a nonholonomic car."""

__version__ = "0.1.0"
