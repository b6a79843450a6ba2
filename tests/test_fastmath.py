"""Polynomial sine and cosine against float64 NumPy."""

import jax
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pushjax.fastmath import sincos


def test_sincos_matches_numpy_over_angles_and_multiples_of_quarter_turns():
    rng = np.random.default_rng(0)
    quarters = np.arange(-400, 401) * (np.pi / 2)  # the quadrant edges, where the swap happens
    x = np.concatenate(
        [
            rng.uniform(-1e3, 1e3, 200_000),
            rng.uniform(-4, 4, 200_000),
            quarters,
            np.nextafter(quarters, np.inf),
            np.nextafter(quarters, -np.inf),
            [0.0, -0.0],
        ]
    ).astype(np.float32)
    s, c = (np.asarray(a, np.float64) for a in jax.jit(sincos)(x))
    xd = x.astype(np.float64)
    assert np.abs(s - np.sin(xd)).max() < 1.2e-7 and np.abs(c - np.cos(xd)).max() < 1.2e-7
    wide = rng.uniform(-1e5, 1e5, 100_000).astype(np.float32)
    s, c = (np.asarray(a, np.float64) for a in sincos(wide))
    assert np.abs(s - np.sin(wide.astype(np.float64))).max() < 2e-6
    assert np.abs(c - np.cos(wide.astype(np.float64))).max() < 2e-6


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e3, 1e3, width=32))
def test_sincos_of_any_angle(x):
    s, c = (float(a) for a in sincos(np.float32(x)))
    assert abs(s - np.sin(np.float64(np.float32(x)))) < 1.2e-7
    assert abs(c - np.cos(np.float64(np.float32(x)))) < 1.2e-7


def test_sincos_of_non_finite_and_too_large_inputs_is_nan():
    """Beyond the exact range reduction the answer would be wrong (at 1e9 far outside [-1, 1])."""
    s, c = sincos(np.array([np.nan, np.inf, -np.inf, 1.01e5, -2e5, 1e9, 3e38], np.float32))
    assert np.isnan(np.asarray(s)).all() and np.isnan(np.asarray(c)).all()
    s, c = sincos(np.float32(1e5))
    assert abs(float(s) - np.sin(1e5)) < 2e-6 and abs(float(c) - np.cos(1e5)) < 2e-6
